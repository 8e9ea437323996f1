"""The QP of Eq. 15 as values, and its solvers.

    min_u ‖u − û‖²   s.t.   L_i u ≥ b_i := −(a_i + α(h̃_i))  for every barrier row,
                            lo ≤ u ≤ hi                      where ctrl is limited.

:func:`build_qp` stacks rows and bounds into a :class:`QP` that can be inspected without solving;
:func:`project_halfspace` and :func:`project_halfspace_box` solve one row exactly; :class:`OsqpQP`
keeps one ``osqp.OSQP`` problem, updated and warm-started each call, for several rows;
:class:`QpsolversQP` hands the same problem to any solver that qpsolvers knows.
When the rows cannot all hold, every solver returns its best effort and says so (``feasible``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import osqp
from numpy.typing import NDArray
from scipy import sparse

from mjcbf.errors import UnknownNameError
from mjcbf.safety import kernels

Array = NDArray[np.float64]

NORM_EPS = 1e-12  # ‖L‖² below this counts as L = 0 (erratum 5): the row cannot be steered
FEASIBILITY_TOL = kernels.FEASIBILITY_TOL  # [m/s] a row holds when L u − b ≥ −FEASIBILITY_TOL
SLACK_WEIGHT = 1e6  # weight ρ of the squared slack that relaxes infeasible rows


class QP(NamedTuple):
    """The filter's QP: rows ``L u ≥ b`` and bounds ``lo ≤ u ≤ hi`` (None when unbounded).

    Attributes:
        u_nominal: û. Shape (nu,).
        L: Row coefficients. Shape (m, nu).
        b: Row right-hand sides, b = −(a + α(h̃)). Shape (m,).
        lo, hi: Ctrl bounds. Shape (nu,) or None.
    """

    u_nominal: Array
    L: Array
    b: Array
    lo: Array | None
    hi: Array | None


class Solution(NamedTuple):
    """A solver's answer: ``u`` (finite always), ``feasible``, ``slack`` = max(b − L u, 0)."""

    u: Array
    feasible: bool
    slack: float
    solver: str


def build_qp(u_nominal: Array, L: Array, b: Array, lo: Array | None, hi: Array | None) -> QP:
    """Stack the rows and bounds of Eq. 15 (pure: nothing is solved)."""
    return QP(u_nominal=u_nominal, L=np.atleast_2d(L), b=np.atleast_1d(b), lo=lo, hi=hi)


def row_slack(qp: QP, u: Array) -> float:
    """How much the rows are violated at u: max(0, max_i b_i − L_i u); inf when a row or u is
    not a number (a NaN row is never met)."""
    if qp.b.size == 0:
        return 0.0
    worst = float(np.max(qp.b - qp.L @ u))
    if math.isnan(worst):
        return math.inf
    return max(0.0, worst)


def _result(qp: QP, u: Array, solver: str) -> Solution:
    slack = row_slack(qp, u)
    return Solution(u=u, feasible=slack <= FEASIBILITY_TOL, slack=slack, solver=solver)


def project_halfspace(u_nominal: Array, L: Array, b: float) -> Solution:
    """Exact solution of one row, no bounds (Eq. 14 as a projection):
    u = û + max(0, b − L û) Lᵀ/‖L‖². With ‖L‖ ≈ 0 (erratum 5) u = û, feasible iff b ≤ 0."""
    u = np.empty_like(u_nominal)
    feasible, slack = kernels.project_halfspace(u_nominal, L, b, u)
    return Solution(u=u, feasible=bool(feasible), slack=float(slack), solver="closed_form")


def project_halfspace_box(u_nominal: Array, L: Array, b: float, lo: Array, hi: Array) -> Solution:
    """Exact solution of one row with box bounds (see ``kernels.project_halfspace_box``): the
    least λ ≥ 0 with L clip(û + λL) ≥ b, found by sweeping where coordinates meet the box. When
    even the best corner of the box misses b, that corner is returned with ``feasible=False``."""
    u = np.empty_like(u_nominal)
    feasible, slack = kernels.project_halfspace_box(u_nominal, L, b, lo, hi, u)
    return Solution(u=u, feasible=bool(feasible), slack=float(slack), solver="closed_form_box")


_OSQP_SETTINGS = {
    "verbose": False,
    "eps_abs": 1e-10,
    "eps_rel": 1e-10,
    "polishing": True,
    "warm_starting": True,
    "max_iter": 20000,
}
_OSQP_INFEASIBLE = {
    osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE,
    osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE,
}
_INF = 1e30


def normalize_rows(qp: QP) -> QP:
    """The same QP with every row scaled to unit norm: the same feasible set, better conditioned
    (the sampled-data V rows are ~1e-5 the size of the h̃ rows)."""
    norms = np.linalg.norm(qp.L, axis=1)
    scale = 1.0 / np.where(norms > np.sqrt(NORM_EPS), norms, 1.0)
    return qp._replace(L=qp.L * scale[:, None], b=qp.b * scale)


# DAQP's default primal tolerance (1e-6) accepts rows missed by ~1e-7 m/s; the rows here are
# scaled to unit norm, so ask for what the filter reports as feasible (FEASIBILITY_TOL) and less.
_DAQP_SETTINGS = {"primal_tol": 1e-10, "dual_tol": 1e-12}


class DaqpQP:
    """Several rows and/or bounds with DAQP, a dual active-set solver: exact (the active set is
    identified, then solved as equations) and fast for the small dense QPs of a filter.

    When the hard problem is infeasible it solves ``min ‖u − û‖² + ρ‖s‖²`` s.t. ``L u + s ≥ b``,
    ``s ≥ 0`` and the bounds, and reports ``feasible=False``.
    """

    def __init__(self, nu: int) -> None:
        import daqp

        self.nu = nu
        self._solve_qp = daqp.solve
        self._H = np.eye(nu)
        self._unbounded = (np.full(nu, -_INF), np.full(nu, _INF))
        self._buffers: dict[int, tuple[Array, Array, Array, Array, NDArray[np.int32]]] = {}

    def _run(self, H: Array, f: Array, A: Array, lo: Array, hi: Array) -> Array | None:
        sense = np.zeros(lo.size, dtype=np.int32)
        x, _, exitflag, _ = self._solve_qp(H, f, A, hi, lo, sense, **_DAQP_SETTINGS)
        return np.asarray(x, dtype=np.float64) if exitflag > 0 else None

    def _arrays(self, m: int) -> tuple[Array, Array, Array, Array, NDArray[np.int32]]:
        """Reused (A, lower, upper, f, sense) for nu simple bounds followed by m rows."""
        if m not in self._buffers:
            nu = self.nu
            upper = np.full(nu + m, _INF)
            sense = np.zeros(nu + m, np.int32)
            self._buffers[m] = (np.zeros((m, nu)), np.zeros(nu + m), upper, np.zeros(nu), sense)
        return self._buffers[m]

    def solve(self, qp: QP) -> Solution:
        lo, hi = (qp.lo, qp.hi) if qp.lo is not None and qp.hi is not None else self._unbounded
        A, lower, upper, f, sense = self._arrays(qp.b.size)
        kernels.qp_arrays(qp.u_nominal, qp.L, qp.b, lo, hi, A, lower, upper, f)
        x, _, exitflag, _ = self._solve_qp(self._H, f, A, upper, lower, sense, **_DAQP_SETTINGS)
        if exitflag <= 0:
            return self._relaxed(qp, lo, hi, A, lower[self.nu :])
        u = np.empty(self.nu)
        slack = float(kernels.clip_and_slack(x, qp.L, qp.b, lo, hi, u))
        return Solution(u=u, feasible=slack <= FEASIBILITY_TOL, slack=slack, solver="daqp")

    def _relaxed(self, qp: QP, lo: Array, hi: Array, A_unit: Array, b_unit: Array) -> Solution:
        """The hard problem is infeasible: relax the (unit) rows with a heavily weighted slack."""
        nu, m = self.nu, qp.b.size
        H = np.diag(np.concatenate([np.ones(nu), np.full(m, SLACK_WEIGHT)]))
        f = np.concatenate([-qp.u_nominal, np.zeros(m)])
        A = np.hstack([A_unit, np.eye(m)])
        lower = np.concatenate([lo, np.zeros(m), b_unit])
        upper = np.concatenate([hi, np.full(m, _INF), np.full(m, _INF)])
        x = self._run(H, f, A, lower, upper)
        if x is None:
            return _fallback(qp, "daqp")
        sol = _result(qp, np.clip(x[:nu], lo, hi), "daqp")
        return sol._replace(feasible=sol.feasible and sol.slack == 0.0)


def _dense_csc(n_rows: int, n_cols: int) -> sparse.csc_matrix:
    """A CSC matrix whose every entry is stored (so ``update(Ax=...)`` keeps its pattern)."""
    indptr = np.arange(0, n_rows * (n_cols + 1), n_rows)
    indices = np.tile(np.arange(n_rows), n_cols)
    return sparse.csc_matrix((np.ones(n_rows * n_cols), indices, indptr), shape=(n_rows, n_cols))


class OsqpQP:
    """Several rows and/or bounds with one persistent ``osqp.OSQP`` problem per shape.

    Variables x = u (hard problem) or x = (u, s) (relaxed problem, used only when the hard one is
    primal infeasible: ``min ‖u − û‖² + ρ‖s‖²`` s.t. ``L u + s ≥ b``, ``s ≥ 0``, bounds).
    The constraint matrix is dense: rows of L, then the identity of the bounds.
    """

    def __init__(self, nu: int, m: int, bounded: bool) -> None:
        self.nu, self.m, self.bounded = nu, m, bounded
        self._hard = self._setup(relaxed=False)
        self._relaxed: osqp.OSQP | None = None

    def __getstate__(self) -> dict[str, object]:
        """The state without the ``osqp.OSQP`` problems (native objects that do not pickle):
        a copy sets them up again, cold-started, and gives the same answers to solver
        tolerance."""
        return {"nu": self.nu, "m": self.m, "bounded": self.bounded}

    def __setstate__(self, state: dict[str, object]) -> None:
        self.__dict__.update(state)
        self._hard = self._setup(relaxed=False)
        self._relaxed = None

    def _setup(self, relaxed: bool) -> osqp.OSQP:
        nu, m = self.nu, self.m
        nx = nu + (m if relaxed else 0)
        n_rows = m + (nu if self.bounded else 0) + (m if relaxed else 0)
        weights = np.concatenate([np.ones(nu), np.full(nx - nu, SLACK_WEIGHT)])
        P = sparse.diags(weights, format="csc")
        A = _dense_csc(n_rows, nx)
        solver = osqp.OSQP()
        solver.setup(
            P=P,
            q=np.zeros(nx),
            A=A,
            l=np.full(n_rows, -_INF),
            u=np.full(n_rows, _INF),
            **_OSQP_SETTINGS,
        )
        return solver

    def _matrix(self, qp: QP, relaxed: bool) -> tuple[Array, Array, Array]:
        nu, m = self.nu, self.m
        blocks, lower, upper = [], [qp.b], [np.full(m, _INF)]
        if relaxed:
            blocks.append(np.hstack([qp.L, np.eye(m)]))
        else:
            blocks.append(qp.L)
        if self.bounded:
            assert qp.lo is not None and qp.hi is not None
            eye = np.eye(nu, nu + (m if relaxed else 0))
            blocks.append(eye)
            lower.append(qp.lo)
            upper.append(qp.hi)
        if relaxed:
            blocks.append(np.hstack([np.zeros((m, nu)), np.eye(m)]))
            lower.append(np.zeros(m))
            upper.append(np.full(m, _INF))
        A = np.vstack(blocks)
        return A.ravel(order="F"), np.concatenate(lower), np.concatenate(upper)

    def solve(self, qp: QP) -> Solution:
        """Solve with every row scaled to unit norm; slack is in the rows' own units."""
        sol = self._solve_scaled(normalize_rows(qp))
        return _result(qp, sol.u, sol.solver)._replace(feasible=sol.feasible)

    def _solve_scaled(self, qp: QP) -> Solution:
        Ax, lower, upper = self._matrix(qp, relaxed=False)
        self._hard.update(q=-qp.u_nominal, l=lower, u=upper, Ax=Ax)
        res = self._hard.solve(raise_error=False)
        status = res.info.status_val
        if status not in _OSQP_INFEASIBLE and res.x is not None and np.all(np.isfinite(res.x)):
            u = np.asarray(res.x[: self.nu], dtype=np.float64)
            if qp.lo is not None and qp.hi is not None:
                u = np.clip(u, qp.lo, qp.hi)
            return _result(qp, u, "osqp")
        if self._relaxed is None:
            self._relaxed = self._setup(relaxed=True)
        Ax, lower, upper = self._matrix(qp, relaxed=True)
        q = np.concatenate([-qp.u_nominal, np.zeros(self.m)])
        self._relaxed.update(q=q, l=lower, u=upper, Ax=Ax)
        res = self._relaxed.solve(raise_error=False)
        if res.x is None or not np.all(np.isfinite(res.x)):
            return _fallback(qp, "osqp")
        u = np.asarray(res.x[: self.nu], dtype=np.float64)
        if qp.lo is not None and qp.hi is not None:
            u = np.clip(u, qp.lo, qp.hi)
        sol = _result(qp, u, "osqp")
        return sol._replace(feasible=False) if sol.slack > 0.0 else sol


def _fallback(qp: QP, solver: str) -> Solution:
    """Best effort when a solver returns nothing: û clipped to the bounds (always finite)."""
    u = qp.u_nominal if qp.lo is None or qp.hi is None else np.clip(qp.u_nominal, qp.lo, qp.hi)
    sol = _result(qp, np.array(u, dtype=np.float64), solver)
    return sol._replace(feasible=False)


class QpsolversQP:
    """The same QP through ``qpsolvers.solve_qp`` with a named solver (rebuilt each call)."""

    def __init__(self, name: str) -> None:
        import qpsolvers

        if name not in qpsolvers.available_solvers:
            raise UnknownNameError(
                f"unknown or uninstalled QP solver {name!r}; available: "
                f"{', '.join(['auto', *sorted(qpsolvers.available_solvers)])}"
            )
        self.name = name
        self._solve_qp = qpsolvers.solve_qp

    def solve(self, qp: QP) -> Solution:
        nu, m = qp.u_nominal.shape[0], qp.b.shape[0]
        x = self._solve_qp(
            np.eye(nu), -qp.u_nominal, -qp.L, -qp.b, lb=qp.lo, ub=qp.hi, solver=self.name
        )
        if x is not None and np.all(np.isfinite(x)):
            sol = _result(qp, np.asarray(x, dtype=np.float64), self.name)
            if sol.feasible:
                return sol
        P = np.diag(np.concatenate([np.ones(nu), np.full(m, SLACK_WEIGHT)]))
        q = np.concatenate([-qp.u_nominal, np.zeros(m)])
        G = -np.hstack([qp.L, np.eye(m)])
        lb = np.concatenate([qp.lo if qp.lo is not None else np.full(nu, -np.inf), np.zeros(m)])
        ub = np.concatenate(
            [qp.hi if qp.hi is not None else np.full(nu, np.inf), np.full(m, np.inf)]
        )
        x = self._solve_qp(P, q, G, -qp.b, lb=lb, ub=ub, solver=self.name)
        if x is None or not np.all(np.isfinite(x)):
            return _fallback(qp, self.name)
        sol = _result(qp, np.asarray(x[:nu], dtype=np.float64), self.name)
        return sol._replace(feasible=sol.slack <= FEASIBILITY_TOL)
