"""A compiled dual active-set solver for the filter's QP (Eq. 15) with several rows.

    min_u ½‖u − û‖²   s.t.   A_j u ≥ b_j   (j = 1..m: the barrier rows, then the ctrl box as
                                            rows e_iᵀu ≥ lo_i and −e_iᵀu ≥ −hi_i)

This is the method of Goldfarb & Idnani (1983), "A numerically stable dual method for solving
strictly convex quadratic programs", Math. Programming 27, 1-33, for the Hessian G = I (so the
factor L of G = L Lᵀ is I, and the starting J = L⁻ᵀ = I). It starts at the unconstrained
minimum u = û, adds the most violated row at each step and drops a row whose multiplier would
turn negative, keeping J orthogonal and R upper triangular with Jᵀ N = [R; 0] for the active
normals N by Givens rotations. Every full step raises the dual objective, so the active set never
repeats and the answer is exact (the active rows hold as equations) after finitely many steps; a
row that no step can reach, and that is missed by more than round-off, proves the QP infeasible
(in exact arithmetic; in floating point, nearly dependent rows can be reported INFEASIBLE where a
solver with other tolerances finds an answer, which is why the filter then asks DAQP).

Why here: the filter's QPs are tiny (nu ≤ ~10 unknowns, a few dozen rows), where a solver's
Python entry costs more than its arithmetic (DAQP: ~10 µs per call from Python, ~0.5 µs inside).
Compiled into the same kernel as the rows (``kernels.filter_rows``), the whole QP costs about a
microsecond. Infeasible problems go to DAQP's relaxed problem (``mjcbf.safety.qp.DaqpQP``), which
finds the best effort with a slack.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

OPTIMAL, INFEASIBLE, NOT_CONVERGED = 0, 1, 2
# a (unit) row holds when A_j u − b_j ≥ −VIOLATION_TOL (1 + |b_j| + Σ_i |A_ji u_i|): relative to
# the terms of the sum, whose round-off grows with them
VIOLATION_TOL = 1e-12
ROUNDOFF_TOL = 1e-9  # the same, for a row that no step can reach: skipped within it, or not
_LARGE = 1e300  # the scale of a row's round-off is capped here (an inf b_j stays violated)
_DEPENDENT = 1e-14  # ‖d₂‖² = zᵀA_p below this: row p lies in the span of the active rows
_MAX_ITER_PER_ROW = 10  # the iteration limit is this times (rows + unknowns)


@njit(cache=True, nogil=True, inline="always")
def _rotate_columns(J, i, k, c, s):
    """Columns i, k of J ← (c J_i + s J_k, −s J_i + c J_k): one Givens rotation."""
    for r in range(J.shape[0]):
        a, b = J[r, i], J[r, k]
        J[r, i] = c * a + s * b
        J[r, k] = -s * a + c * b


@njit(cache=True, nogil=True, inline="always")
def _givens(a, b):
    """(c, s, ρ) with c a + s b = ρ = √(a² + b²) and −s a + c b = 0."""
    rho = math.hypot(a, b)
    if rho == 0.0:
        return 1.0, 0.0, 0.0
    return a / rho, b / rho, rho


@njit(cache=True, nogil=True)
def _drop(J, R, active, mult, q, k):
    """Remove the k-th of the q active rows: R loses column k, and Givens rotations on rows
    k..q−2 of R (and the same columns of J) make it upper triangular again. Returns q − 1."""
    for j in range(k, q - 1):
        active[j] = active[j + 1]
        mult[j] = mult[j + 1]
        for r in range(q):
            R[r, j] = R[r, j + 1]
    for j in range(k, q - 1):  # R[j + 1, j] is the subdiagonal entry left behind
        c, s, rho = _givens(R[j, j], R[j + 1, j])
        R[j, j], R[j + 1, j] = rho, 0.0
        for col in range(j + 1, q - 1):
            a, b = R[j, col], R[j + 1, col]
            R[j, col] = c * a + s * b
            R[j + 1, col] = -s * a + c * b
        _rotate_columns(J, j, j + 1, c, s)
    for r in range(q):
        R[r, q - 1] = 0.0
    return q - 1


@njit(cache=True, nogil=True, inline="always")
def _gap(A, b, u, j):
    """(A_j u − b_j, min(1 + |b_j| + Σ_i |A_ji u_i|, ``_LARGE``)): row j's slack at u and the
    scale of its round-off (capped, so that an infinite slack never passes the test)."""
    s, scale = -b[j], 1.0 + abs(b[j])
    for i in range(u.shape[0]):
        term = A[j, i] * u[i]
        s += term
        scale += abs(term)
    return s, min(scale, _LARGE)


@njit(cache=True, nogil=True)
def solve_unit_rows(u_hat, A, b, u):
    """min ½‖u − û‖² s.t. A u ≥ b by the dual active-set method (module docstring), into ``u``.

    Args:
        u_hat: û. Shape (n,).
        A: The rows, best scaled to unit norm (the violation test is relative to the terms of
            A_j u − b_j, not to ‖A_j‖). Shape (m, n).
        b: Right-hand sides. Shape (m,).
        u: Output. Shape (n,).

    Returns:
        OPTIMAL (every row holds within ``VIOLATION_TOL`` of its scale, a skipped row within
        ``ROUNDOFF_TOL``: ``kernels.filter_rows`` hands an answer that misses a row by more
        than ``FEASIBILITY_TOL`` to DAQP), INFEASIBLE (a row that no step can reach is missed by
        more than round-off: no u
        meets every row, up to the tolerances; ``u`` is the last iterate, not a best effort) or
        NOT_CONVERGED (the iteration limit, or round-off after a partial step; only through
        round-off).
    """
    n, m = u_hat.shape[0], b.shape[0]
    J = np.eye(n)
    R = np.zeros((n, n))
    active = np.empty(n, dtype=np.int64)
    mult = np.zeros(n + 1)  # the active rows' multipliers, then the entering row's
    is_active = np.zeros(m, dtype=np.bool_)
    skipped = np.zeros(m, dtype=np.bool_)  # missed within ROUNDOFF_TOL, no step can reach it
    d, z, r = np.empty(n), np.empty(n), np.empty(n)
    for i in range(n):
        u[i] = u_hat[i]
    q = 0
    for _ in range(_MAX_ITER_PER_ROW * (m + n)):
        # step 1: the most violated row p (none: u is optimal)
        p, worst = -1, 0.0
        for j in range(m):
            if is_active[j] or skipped[j]:
                continue
            s, scale = _gap(A, b, u, j)
            if s != s:  # a NaN row is never met
                return INFEASIBLE
            if s < -VIOLATION_TOL * scale and s < worst:
                p, worst = j, s
        if p < 0:  # every row holds; a skipped row must still be within ROUNDOFF_TOL
            for j in range(m):
                if skipped[j]:
                    s, scale = _gap(A, b, u, j)
                    if s < -ROUNDOFF_TOL * scale:
                        return NOT_CONVERGED
            return OPTIMAL
        mult[q] = 0.0
        while True:  # step 2: move towards meeting row p, dropping rows on the way
            # d = Jᵀ A_p; z = J₂ d₂ (the primal direction); r = R⁻¹ d₁ (the dual direction)
            for k in range(n):
                acc = 0.0
                for i in range(n):
                    acc += J[i, k] * A[p, i]
                d[k] = acc
            for i in range(n):
                acc = 0.0
                for k in range(q, n):
                    acc += J[i, k] * d[k]
                z[i] = acc
            for k in range(q - 1, -1, -1):
                acc = d[k]
                for col in range(k + 1, q):
                    acc -= R[k, col] * r[col]
                r[k] = acc / R[k, k]
            # t1: the longest dual step before an active multiplier reaches zero (row k)
            t1, k_drop = math.inf, -1
            for k in range(q):
                if r[k] > 0.0 and mult[k] / r[k] < t1:
                    t1, k_drop = mult[k] / r[k], k
            # t2: the full step that meets row p
            s, scale = _gap(A, b, u, p)
            zA = 0.0  # = ‖d₂‖²
            for i in range(n):
                zA += z[i] * A[p, i]
            t2 = -s / zA if zA > _DEPENDENT else math.inf
            t = min(t1, t2)
            if t == math.inf:  # row p cannot be met together with the active rows ...
                if s < -ROUNDOFF_TOL * scale:
                    return INFEASIBLE
                if mult[q] != 0.0:  # ... and partial steps for it moved the multipliers
                    return NOT_CONVERGED
                skipped[p] = True  # ... but it misses by less than ROUNDOFF_TOL, nothing moved
                break
            for k in range(q):
                mult[k] -= t * r[k]
            mult[q] += t
            if t2 < math.inf:
                for i in range(n):
                    u[i] += t * z[i]
            if t == t2:  # add p: rotate d₂ onto its first entry, R gains column q
                for k in range(n - 1, q, -1):
                    c, sn, rho = _givens(d[k - 1], d[k])
                    d[k - 1], d[k] = rho, 0.0
                    _rotate_columns(J, k - 1, k, c, sn)
                for k in range(q + 1):  # |d[q]| = ‖d₂‖ > 0: p is independent of them
                    R[k, q] = d[k]
                active[q] = p
                is_active[p] = True
                q += 1
                break
            entering = mult[q]  # drop row k_drop, keep p's multiplier, and step again
            is_active[active[k_drop]] = False
            q = _drop(J, R, active, mult, q, k_drop)
            mult[q] = entering
    return NOT_CONVERGED


@njit(cache=True, nogil=True, inline="always")
def _norm(row):
    """‖row‖₂ without overflow or underflow (scaled by its largest entry); NaN stays NaN."""
    big = 0.0
    for x in row:
        if x != x:
            return x
        big = max(big, abs(x))
    if big == 0.0 or big == math.inf:
        return big
    acc = 0.0
    for x in row:
        acc += (x / big) ** 2
    return big * math.sqrt(acc)


@njit(cache=True, nogil=True)
def solve_box_rows(u_hat, L, b, lo, hi, u):
    """min ½‖u − û‖² s.t. L u ≥ b, lo ≤ u ≤ hi (an infinite side is no row) into ``u``; the rows
    of L scaled to unit norm (the same feasible set). Returns the code of
    :func:`solve_unit_rows`; ``u`` is only meaningful for OPTIMAL (where round-off may leave it
    a rounding error outside the box: ``kernels.clip_and_slack`` clips it and measures the
    rows' slack)."""
    n, m = u_hat.shape[0], b.shape[0]
    A = np.zeros((m + 2 * n, n))
    rhs = np.empty(m + 2 * n)
    rows = 0
    for j in range(m):
        norm = _norm(L[j])
        if norm <= 1e-12:  # L = 0 (erratum 5): met by every u, or by none
            if not b[j] <= 0.0:  # NaN too
                return INFEASIBLE
            continue
        scale = 1.0 / norm
        for i in range(n):
            A[rows, i] = L[j, i] * scale
        rhs[rows] = b[j] * scale
        rows += 1
    for i in range(n):
        if lo[i] > -math.inf:
            A[rows, i] = 1.0
            rhs[rows] = lo[i]
            rows += 1
        if hi[i] < math.inf:
            A[rows, i] = -1.0
            rhs[rows] = -hi[i]
            rows += 1
    return solve_unit_rows(u_hat, A[:rows], rhs[:rows], u)
