"""Compiled (numba) kernels of the filter's hot path: the barrier rows and the one-row QP.

The rows of Eqs. 9-13 and the exact one-row projections are a few dozen flops each; in numpy
they cost ~20 small calls (~1 µs apiece), compiled they cost well under a microsecond, so the
filter's time is dominated by the MuJoCo queries it must make (``mj_jacSite``, ``mj_jacDot``,
``mj_solveM``). Every kernel is a pure function of arrays; the readable entry points are
:meth:`mjcbf.Sphere.row`, :meth:`mjcbf.HalfSpace.row` and the projections in
:mod:`mjcbf.safety.qp`, which call these.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from mjcbf.safety import activeset

SPHERE, HALFSPACE = 0, 1
_MIN_DISTANCE = 1e-12  # [m] at a sphere's centre the normal is arbitrary: take +x
_NORM_EPS = 1e-12  # ‖L‖² below this counts as L = 0 (erratum 5)
_STEER_EPS = 1e-6  # |L_i| below this: coordinate i does not steer the row
MAX_VALUE = 1e10  # mjMAXVAL: MuJoCo resets the data beyond it (qpos, qvel, qacc), zeroes a ctrl
_LARGEST = 1.7976931348623157e308  # the largest float: |x| ≤ it means x is finite
FEASIBILITY_TOL = 1e-7  # [m/s] a row holds when L u − b ≥ −FEASIBILITY_TOL (the one owner)
# filter_rows: the active-set answer, none (use DAQP), or one MuJoCo would not apply (4)
ROWS_SOLVED, ROWS_UNSOLVED, ROWS_UNAPPLICABLE = 0, 1, 4


@njit(cache=True, nogil=True)
def point_rates(jacs, qvel, sol, v, jdq, JMinvB, JMinvc):
    """ṗ = J q̇, J̇ q̇, J M⁻¹ B and J M⁻¹ c from MuJoCo's buffers, in place.

    Args:
        jacs: J (rows 0-2) and J̇ (rows 3-5) of the point [m/rad]. Shape (6, nv).
        qvel: q̇ [rad/s]. Shape (nv,).
        sol: M⁻¹ [Bᵀ; cᵀ] as rows: (M⁻¹B)ᵀ, then (M⁻¹c)ᵀ. Shape (nu + 1, nv).
        v, jdq, JMinvB, JMinvc: Outputs, shapes (3,), (3,), (3, nu), (3,).
    """
    nv = qvel.shape[0]
    nu = sol.shape[0] - 1
    for r in range(3):
        v[r] = 0.0
        jdq[r] = 0.0
        JMinvc[r] = 0.0
        for j in range(nv):
            v[r] += jacs[r, j] * qvel[j]
            jdq[r] += jacs[r + 3, j] * qvel[j]
            JMinvc[r] += jacs[r, j] * sol[nu, j]
        for c in range(nu):
            acc = 0.0
            for j in range(nv):
                acc += jacs[r, j] * sol[c, j]
            JMinvB[r, c] = acc


@njit(cache=True, nogil=True, inline="always")
def _surface(p, kind, geom, k, size, n):
    """V at p and the unit normal n (written in place); returns (V, 1/d), 1/d = 0 for a plane.

    Sphere: V = ‖p − y_o‖ − δ_o, n = (p − y_o)/‖p − y_o‖. Half-space: V = nᵀp − o."""
    n[:] = 0.0
    if kind == SPHERE:
        d2 = 0.0
        for r in range(k):
            n[r] = p[r] - geom[r]
            d2 += n[r] * n[r]
        d = math.sqrt(d2)
        if d < _MIN_DISTANCE:
            n[:] = 0.0
            n[0] = 1.0
            return -size, 1.0 / _MIN_DISTANCE
        for r in range(k):
            n[r] /= d
        return d - size, 1.0 / d
    dist = -size
    for r in range(k):
        n[r] = geom[r]
        dist += n[r] * p[r]
    return dist, 0.0


@njit(cache=True, nogil=True)
def headways(p, v, kinds, geoms, dims, sizes, tau_d, h, V):
    """V and h̃ = V + τ_d nᵀv (Eqs. 8-9) of every obstacle at position p [m] and velocity v
    [m/s], into ``V`` and ``h`` (shape (m,) each)."""
    n = np.zeros(3)
    for i in range(kinds.shape[0]):
        V[i], _ = _surface(p, kinds[i], geoms[i], dims[i], sizes[i], n)
        Vdot = 0.0
        for r in range(dims[i]):
            Vdot += n[r] * v[r]
        h[i] = V[i] + tau_d * Vdot


@njit(cache=True, nogil=True)
def barrier_rows(p, v, jdq, JMinvB, JMinvc, kinds, geoms, dims, sizes, tau_d, L, a, h, V):
    """Rows ``L u + a + α(h̃) ≥ 0`` of every obstacle at the point p (Eqs. 8-13), in place.

    Args:
        p, v, jdq: p [m], ṗ [m/s], J̇q̇ [m/s²]. Shape (3,) each.
        JMinvB, JMinvc: J M⁻¹ B [m/s² per ctrl], J M⁻¹ c [m/s²]. Shapes (3, nu), (3,).
        kinds: SPHERE or HALFSPACE per obstacle. Shape (m,).
        geoms: Sphere centre y_o or half-space unit normal n. Shape (m, 3).
        dims: 2 (distances in x-y only) or 3, per obstacle. Shape (m,).
        sizes: Sphere radius δ_o or half-space offset o [m]. Shape (m,).
        tau_d: Time headway τ_d [s].
        L, a, h, V: Outputs, shapes (m, nu), (m,), (m,), (m,).
    """
    nu = JMinvB.shape[1]
    n = np.zeros(3)
    for i in range(kinds.shape[0]):
        k = dims[i]
        V[i], inv_d = _surface(p, kinds[i], geoms[i], k, sizes[i], n)
        Vdot = 0.0
        vv = 0.0
        drift = 0.0
        for r in range(k):
            Vdot += n[r] * v[r]  # Eq. 9
            vv += v[r] * v[r]
            drift += n[r] * (jdq[r] + JMinvc[r])  # nᵀ J̇q̇ + nᵀ J M⁻¹ c
        for c in range(nu):
            acc = 0.0
            for r in range(k):
                acc += n[r] * JMinvB[r, c]
            L[i, c] = tau_d * acc  # L = τ_d nᵀ J M⁻¹ B (Eq. 13)
        curvature = (vv - Vdot * Vdot) * inv_d  # (‖ṗ‖² − V̇²)/d (Eq. 11)
        a[i] = Vdot + tau_d * (curvature + drift)  # Eq. 13
        h[i] = V[i] + tau_d * Vdot  # h̃ = V + τ_d V̇ (Eq. 8)


@njit(cache=True, nogil=True)
def project_halfspace(u_hat, L, b, u):
    """u = û + max(0, b − L û) Lᵀ/‖L‖² into ``u``; returns (feasible, slack). ‖L‖ ≈ 0: u = û."""
    gap = b
    norm2 = 0.0
    for i in range(u_hat.shape[0]):
        gap -= L[i] * u_hat[i]
        norm2 += L[i] * L[i]
        u[i] = u_hat[i]
    if gap <= 0.0:
        return True, 0.0
    if norm2 <= _NORM_EPS:
        return False, gap
    for i in range(u_hat.shape[0]):
        u[i] += gap / norm2 * L[i]
    return True, 0.0


@njit(cache=True, nogil=True)
def project_halfspace_box(u_hat, L, b, lo, hi, u):
    """Exact min ‖u − û‖² s.t. L u ≥ b, lo ≤ u ≤ hi, into ``u``; returns (feasible, slack).

    KKT: u(λ) = clip(û + λL, lo, hi) for the least λ ≥ 0 with g(λ) = L u(λ) ≥ b. g is piecewise
    linear and non-decreasing, with slope Σ L_i² over the coordinates inside the box; sweeping
    the points where coordinates enter or leave the box finds λ exactly. If the best corner of
    the box misses b, that corner is returned (the least violation) with feasible = False.
    """
    nu = u_hat.shape[0]
    value = 0.0
    for i in range(nu):
        u[i] = min(max(u_hat[i], lo[i]), hi[i])
        value += L[i] * u[i]
    if value >= b:
        return True, 0.0
    best = 0.0
    for i in range(nu):
        if abs(L[i]) > _STEER_EPS:
            best += L[i] * (hi[i] if L[i] > 0.0 else lo[i])
        else:
            best += L[i] * u[i]
    if best < b:
        for i in range(nu):
            if abs(L[i]) > _STEER_EPS:
                u[i] = hi[i] if L[i] > 0.0 else lo[i]
        return False, b - best
    at = np.empty(2 * nu)
    change = np.empty(2 * nu)
    n_events = 0
    slope = 0.0
    for i in range(nu):
        li = L[i]
        if abs(li) <= _STEER_EPS:
            continue
        if li > 0.0:
            enter, leave = (lo[i] - u_hat[i]) / li, (hi[i] - u_hat[i]) / li
        else:
            enter, leave = (hi[i] - u_hat[i]) / li, (lo[i] - u_hat[i]) / li
        if enter > 0.0:
            at[n_events] = enter
            change[n_events] = li * li
            n_events += 1
        elif leave > 0.0:
            slope += li * li  # free from λ = 0
        if leave > 0.0:
            at[n_events] = leave
            change[n_events] = -li * li
            n_events += 1
    order = np.argsort(at[:n_events])
    lam = 0.0
    for e in order:
        reach = value + slope * (at[e] - lam)
        if reach >= b:
            break
        value, lam, slope = reach, at[e], slope + change[e]
    if slope > 0.0:  # slope 0 only through round-off at the last event
        lam += (b - value) / slope
    gap = b
    for i in range(nu):
        u[i] = min(max(u_hat[i] + lam * L[i], lo[i]), hi[i])
        gap -= L[i] * u[i]
    return True, max(0.0, gap)


@njit(cache=True, nogil=True)
def cbf_rows(p, jacs, qvel, sol, kinds, geoms, dims, sizes, tau_d, gamma, L, b, h, V):
    """Every obstacle's row as ``L u ≥ b`` with b = −(a + γ h̃) (Eqs. 8-13, α linear), from
    MuJoCo's buffers (see :func:`point_rates`), into L (m, nu), b, h, V (m,)."""
    nu = sol.shape[0] - 1
    v, jdq, JMinvc = np.empty(3), np.empty(3), np.empty(3)
    JMinvB = np.empty((3, nu))
    a = np.empty(b.shape[0])
    point_rates(jacs, qvel, sol, v, jdq, JMinvB, JMinvc)
    barrier_rows(p, v, jdq, JMinvB, JMinvc, kinds, geoms, dims, sizes, tau_d, L, a, h, V)
    for i in range(b.shape[0]):
        b[i] = -(a[i] + gamma * h[i])


@njit(cache=True, nogil=True)
def filter_one_row(
    p, jacs, qpos, qvel, sol, kinds, geoms, dims, sizes, tau_d, gamma, u_hat, box, u
):
    """The paper's filter in one call: the row (Eqs. 8-13) with α(h̃) = γ h̃, then the exact
    projection (Eqs. 14-15) into ``u``, inside ``box`` (shape (2, nu): lo, hi) unless its first
    entry is NaN. Returns (code, slack, ‖u − û‖, h̃, V): code 0 feasible (u within
    ±``MAX_VALUE``: a ctrl MuJoCo applies), 1 infeasible or u beyond that, 2 û not
    a ctrl MuJoCo applies (NaN, or beyond ±``MAX_VALUE``), 3 a state MuJoCo would reset (qpos or
    qvel NaN or beyond ±``MAX_VALUE``); nothing computed for 2 and 3."""
    nu = u_hat.shape[0]
    if not within(u_hat, MAX_VALUE):
        return 2, 0.0, 0.0, 0.0, 0.0
    if not (within(qpos, MAX_VALUE) and within(qvel, MAX_VALUE)):
        return 3, 0.0, 0.0, 0.0, 0.0
    v, jdq, JMinvc = np.empty(3), np.empty(3), np.empty(3)
    JMinvB = np.empty((3, nu))
    L, a, h, V = np.empty((1, nu)), np.empty(1), np.empty(1), np.empty(1)
    point_rates(jacs, qvel, sol, v, jdq, JMinvB, JMinvc)
    barrier_rows(p, v, jdq, JMinvB, JMinvc, kinds, geoms, dims, sizes, tau_d, L, a, h, V)
    b = -(a[0] + gamma * h[0])
    if math.isnan(box[0, 0]):
        feasible, slack = project_halfspace(u_hat, L[0], b, u)
    else:
        feasible, slack = project_halfspace_box(u_hat, L[0], b, box[0], box[1], u)
    correction = 0.0
    for i in range(nu):
        correction += (u[i] - u_hat[i]) ** 2
    code = 0 if feasible and within(u, MAX_VALUE) else 1
    return code, slack, math.sqrt(correction), h[0], V[0]


@njit(cache=True, nogil=True)
def filter_rows(
    p, jacs, qpos, qvel, sol, u_hat, u, rows, kinds, geoms, dims, sizes, tau_d, gamma, box
):
    """Several obstacles in one call: every row (Eqs. 8-13, α(h̃) = γ h̃) into L, b, h, V (see
    :func:`cbf_rows`), which are the parts of ``rows`` (:func:`rows_parts`: one argument, not
    four, for a cheaper call), then the QP (Eq. 15) inside ``box`` (shape (2, nu): lo, hi; ±inf
    where unbounded) by the dual active-set method (``mjcbf.safety.activeset``) into
    ``u``. The arguments from ``rows`` on are the same at every call (the caller keeps them as
    one tuple). Returns (code, slack, ‖u − û‖, min h̃, min V, index of the least V): code
    ROWS_SOLVED (u is the answer; slack = max(0, max_r b_r − L_r u) ≤ ``FEASIBILITY_TOL``),
    ROWS_UNAPPLICABLE (the answer, beyond ±``MAX_VALUE``: MuJoCo would zero it), ROWS_UNSOLVED
    (the rows cannot all hold, round-off stopped the method, or its answer misses a row by
    more than ``FEASIBILITY_TOL``: u is no answer, the caller solves the rows otherwise), or as
    :func:`filter_one_row`, 2 (û not a ctrl MuJoCo applies) and 3 (a state MuJoCo would reset,
    or rows beyond float range); nothing solved for 2 and 3."""
    if not within(u_hat, MAX_VALUE):
        return 2, 0.0, 0.0, 0.0, 0.0, 0
    if not (within(qpos, MAX_VALUE) and within(qvel, MAX_VALUE)):
        return 3, 0.0, 0.0, 0.0, 0.0, 0
    nu = u_hat.shape[0]
    L, b, h, V = rows_parts(rows, nu)
    cbf_rows(p, jacs, qvel, sol, kinds, geoms, dims, sizes, tau_d, gamma, L, b, h, V)
    if not (finite(L) and finite(b) and finite(h)):
        return 3, 0.0, 0.0, 0.0, 0.0, 0
    lo, hi = box[0], box[1]
    code = activeset.solve_box_rows(u_hat, L, b, lo, hi, u)
    slack = clip_and_slack(u, L, b, lo, hi, u)  # u stays in the box despite round-off
    correction = 0.0
    for i in range(nu):
        correction += (u[i] - u_hat[i]) ** 2
    nearest = np.argmin(V)
    if code != activeset.OPTIMAL or not slack <= FEASIBILITY_TOL:  # a row missed: DAQP decides
        return ROWS_UNSOLVED, slack, math.sqrt(correction), h.min(), V[nearest], nearest
    if not within(u, MAX_VALUE):  # an answer MuJoCo would zero: no answer
        return ROWS_UNAPPLICABLE, slack, math.sqrt(correction), h.min(), V[nearest], nearest
    return ROWS_SOLVED, slack, math.sqrt(correction), h.min(), V[nearest], nearest


@njit(cache=True, nogil=True)
def rows_parts(rows, nu):
    """(L (m, nu), b (m,), h̃ (m,), V (m,)): views of the flat buffer ``rows`` of m (nu + 3)
    entries, each part contiguous."""
    m = rows.shape[0] // (nu + 3)
    return (
        rows[: m * nu].reshape((m, nu)),
        rows[m * nu : m * (nu + 1)],
        rows[m * (nu + 1) : m * (nu + 2)],
        rows[m * (nu + 2) :],
    )


@njit(cache=True, nogil=True)
def qp_arrays(u_hat, L, b, lo, hi, A, lower, upper, f):
    """DAQP's arrays for min ½‖u‖² − ûᵀu s.t. lo ≤ u ≤ hi, L u ≥ b with every row scaled to unit
    norm (the same feasible set, better conditioned), into A (m, nu), lower/upper (nu + m,), f."""
    nu, m = u_hat.shape[0], b.shape[0]
    for i in range(nu):
        f[i] = -u_hat[i]
        lower[i], upper[i] = lo[i], hi[i]
    for r in range(m):
        norm2 = 0.0
        for i in range(nu):
            norm2 += L[r, i] * L[r, i]
        scale = 1.0 / max(math.sqrt(norm2), math.sqrt(_NORM_EPS))
        for i in range(nu):
            A[r, i] = L[r, i] * scale
        lower[nu + r] = b[r] * scale


@njit(cache=True, nogil=True)
def clip_and_slack(x, L, b, lo, hi, u):
    """u = clip(x, lo, hi); returns max(0, max_r b_r − L_r u), the rows' violation at u (inf
    when a row or x is not a number: a NaN row is never met)."""
    nu, m = u.shape[0], b.shape[0]
    slack = 0.0
    for i in range(nu):
        if x[i] != x[i]:
            slack = math.inf
        u[i] = min(max(x[i], lo[i]), hi[i])
    for r in range(m):
        gap = b[r]
        for i in range(nu):
            gap -= L[r, i] * u[i]
        if gap != gap:
            return math.inf
        slack = max(slack, gap)
    return slack


@njit(cache=True, nogil=True)
def surface_normals(p, kinds, geoms, dims, sizes, V, N):
    """V and the unit normal n (zero-padded to 3) of every obstacle at p, into V (m,), N (m, 3)."""
    for i in range(kinds.shape[0]):
        V[i], _ = _surface(p, kinds[i], geoms[i], dims[i], sizes[i], N[i])


@njit(cache=True, nogil=True)
def witness_segment(p, kinds, geoms, dims, sizes, k, out):
    """The point p and its nearest point on obstacle k's surface, p − V n, into out (6,)."""
    n = np.zeros(3)
    V, _ = _surface(p, kinds[k], geoms[k], dims[k], sizes[k], n)
    for r in range(3):
        out[r] = p[r]
        out[3 + r] = p[r] - V * n[r]


@njit(cache=True, nogil=True)
def min_distance(p, kinds, geoms, dims, sizes):
    """min over obstacles of V at p [m] (negative inside); NaN when a V is NaN (a NaN p: no
    distance, never read as far)."""
    n = np.zeros(3)
    best = np.inf
    for i in range(kinds.shape[0]):
        V, _ = _surface(p, kinds[i], geoms[i], dims[i], sizes[i], n)
        if not V >= best:  # lower, or NaN
            if V != V:
                return V
            best = V
    return best


@njit(cache=True, nogil=True)
def finite(values):
    """Every entry of ``values`` is finite: ``np.isfinite(values).all()``, at a quarter of its
    cost for a few entries."""
    return within(values, _LARGEST)


@njit(cache=True, nogil=True)
def clipped(x, lo, hi):
    """``np.clip(x, lo, hi)`` for 1-D arrays, with NumPy's semantics to the bit (a NaN x stays
    NaN, a tie gives the bound: max(−0.0, 0.0) is 0.0), in a new array: the same answer at a
    fifth of the call's cost on the hot path. The three must have one shape (else ValueError)."""
    if not (x.shape == lo.shape and x.shape == hi.shape):
        raise ValueError("clipped: x, lo and hi must have one shape")
    out = np.empty(x.shape[0])
    for i in range(x.shape[0]):
        v = x[i]  # NumPy's _NPY_MAX, then _NPY_MIN: a NaN propagates, else (a > b ? a : b)
        if v == v:
            v = v if v > lo[i] else lo[i]
        if v == v:
            v = v if v < hi[i] else hi[i]
        out[i] = v
    return out


@njit(cache=True, nogil=True)
def within(values, bound):
    """Every entry of ``values`` (any shape) is a number with |x| ≤ ``bound`` (NaN is not)."""
    for x in values.flat:
        if not abs(x) <= bound:
            return False
    return True


@njit(cache=True, nogil=True)
def usable(qpos, qvel, mocap_pos, mocap_quat):
    """A state MuJoCo steps as it is: |qpos|, |qvel| ≤ ``MAX_VALUE`` and the mocap poses finite."""
    return (
        within(qpos, MAX_VALUE)
        and within(qvel, MAX_VALUE)
        and finite(mocap_pos)
        and finite(mocap_quat)
    )


_GAIN_SLACK = 1.0 + 1e-12  # rounds the spectral norm up: it bounds a displacement from above


@njit(cache=True, nogil=True)
def spectral_norm(J):
    """‖J‖₂ of a translational Jacobian, shape (3, n) [m/rad]: J scaled by its largest entry s,
    then s times the root of the largest eigenvalue of the 3×3 Gram matrix J Jᵀ (LAPACK's
    symmetric eigensolver, backward stable: error ~1e-16 relative), rounded up by 1e-12
    relative. inf when J has a non-finite entry (no bound: the caller's check fails). An SVD
    gives the same to rounding and costs ~20 µs from Python; this is one compiled call."""
    s = 0.0
    for x in J.flat:
        if not abs(x) <= 1.7976931348623157e308:  # NaN or inf
            return np.inf
        s = max(s, abs(x))
    if s == 0.0:
        return 0.0
    K = J / s
    top = np.linalg.eigvalsh(K @ K.T)[-1]
    return s * math.sqrt(max(top, 0.0)) * _GAIN_SLACK
