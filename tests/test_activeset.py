"""The compiled dual active-set QP (Goldfarb-Idnani with G = I) against DAQP and quadprog, on
random, degenerate and infeasible problems; and the filter's compiled several-rows path that
uses it, against the same filter solving through DAQP."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
import qpsolvers
from hypothesis import given, settings
from hypothesis import strategies as st

from mjcbf import CBFFilter, Sphere
from mjcbf.safety import activeset, kernels
from mjcbf.safety.qp import QP, DaqpQP

INF = math.inf


def _solve(
    u_hat: np.ndarray, L: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> tuple[int, np.ndarray, float]:
    """(code, u clipped to the box, the rows' slack there), as the filter's kernel uses it."""
    u = np.empty_like(u_hat)
    code = activeset.solve_box_rows(u_hat, L, b, lo, hi, u)
    return code, u, float(kernels.clip_and_slack(u, L, b, lo, hi, u))


def _random_feasible(
    rng: np.random.Generator, n: int, m: int, degenerate: bool, boxed: bool
) -> tuple[np.ndarray, ...]:
    """Rows through or around a point x0 inside the box (so the QP is feasible), of norms
    spread over six decades (as the sampled-data rows are); ``degenerate``: every row passes
    through x0, with a duplicated and a scaled copy of a row."""
    L = rng.normal(size=(m, n)) * 10.0 ** rng.uniform(-5, 1, size=(m, 1))
    if degenerate and m > 2:
        L[1] = L[0]
        L[2] = 3.0 * L[0]
    lo = -np.abs(rng.normal(size=n)) - 0.1 if boxed else np.full(n, -INF)
    hi = np.abs(rng.normal(size=n)) + 0.1 if boxed else np.full(n, INF)
    x0 = rng.uniform(np.maximum(lo, -2.0), np.minimum(hi, 2.0))
    margin = np.zeros(m) if degenerate else np.abs(rng.normal(size=m))
    b = L @ x0 - margin * np.linalg.norm(L, axis=1)
    u_hat = x0 + 3.0 * rng.normal(size=n)
    return u_hat, L, b, lo, hi


@pytest.mark.parametrize("degenerate", [False, True])
@pytest.mark.parametrize("boxed", [False, True])
def test_equals_daqp_on_random_feasible_problems(
    rng: np.random.Generator, degenerate: bool, boxed: bool
) -> None:
    for _ in range(300):
        n, m = int(rng.integers(1, 8)), int(rng.integers(1, 30))
        u_hat, L, b, lo, hi = _random_feasible(rng, n, m, degenerate, boxed)
        code, u, slack = _solve(u_hat, L, b, lo, hi)
        assert code == activeset.OPTIMAL
        reference = DaqpQP(n).solve(QP(u_hat, L, b, lo if boxed else None, hi if boxed else None))
        assert reference.feasible
        np.testing.assert_allclose(u, reference.u, atol=1e-8)
        assert slack <= 1e-9 and np.all(u >= lo) and np.all(u <= hi)


def test_equals_quadprog_on_the_filters_shape(rng: np.random.Generator) -> None:
    """Eight rows, two unknowns and a box (the speed benchmark's P8 shape), against an
    independent solver (quadprog, a primal-dual Goldfarb-Idnani of its own, when installed)."""
    solver = "quadprog" if "quadprog" in qpsolvers.available_solvers else "daqp"
    for _ in range(200):
        u_hat, L, b, lo, hi = _random_feasible(rng, 2, 8, degenerate=False, boxed=True)
        code, u, _ = _solve(u_hat, L, b, lo, hi)
        assert code == activeset.OPTIMAL
        x = qpsolvers.solve_qp(np.eye(2), -u_hat, -L, -b, lb=lo, ub=hi, solver=solver)
        assert x is not None
        np.testing.assert_allclose(u, x, atol=1e-7)


def test_a_safe_nominal_comes_back_bitwise() -> None:
    u_hat = np.array([0.3, -0.2])
    L = np.array([[1.0, 0.0], [0.0, 1.0]])
    b = np.array([0.0, -1.0])  # û meets both rows, strictly
    code, u, slack = _solve(u_hat, L, b, np.full(2, -1.0), np.full(2, 1.0))
    assert code == activeset.OPTIMAL and slack == 0.0
    np.testing.assert_array_equal(u, u_hat)


def test_the_answer_of_a_known_vertex() -> None:
    """û = (0, 0), rows u₀ ≥ 1 and u₀ + u₁ ≥ 3: the answer is (1.5, 1.5) with only the second
    row active (its projection already meets the first)."""
    code, u, _ = _solve(
        np.zeros(2), np.array([[1.0, 0.0], [1.0, 1.0]]), np.array([1.0, 3.0]),
        np.full(2, -INF), np.full(2, INF),
    )  # fmt: skip
    assert code == activeset.OPTIMAL
    np.testing.assert_allclose(u, [1.5, 1.5], atol=1e-15)


def test_a_row_that_must_be_dropped() -> None:
    """û = (0, 0), rows u₀ + u₁ ≥ 2.9, u₀ ≥ 2, u₁ ≥ 1: the most violated row, u₀ + u₁ ≥ 2.9,
    enters first (to (1.45, 1.45)), then u₀ ≥ 2 (to (2, 0.9)); u₁ ≥ 1 is then violated with
    both others active, and the first leaves the active set on the way to (2, 1)."""
    L = np.array([[1.0, 1.0], [1.0, 0.0], [0.0, 1.0]])
    b = np.array([2.9, 2.0, 1.0])
    code, u, _ = _solve(np.zeros(2), L, b, np.full(2, -INF), np.full(2, INF))
    assert code == activeset.OPTIMAL
    x = qpsolvers.solve_qp(np.eye(2), np.zeros(2), -L, -b, solver="daqp")
    assert x is not None
    np.testing.assert_allclose(u, x, atol=1e-12)
    np.testing.assert_allclose(u, [2.0, 1.0], atol=1e-12)


def test_rows_through_one_vertex_at_a_large_scale() -> None:
    """Three rows through one point, ctrl about 100 (found in review): the dependent third row
    is met up to round-off, not reported infeasible (an absolute tolerance did)."""
    u_hat = np.array([-29.45931168200805, -26.5173732140603])
    L = np.array(
        [
            [0.485657155816304, 1.0025910411460128],
            [-0.9472910070007096, 0.4362169946282233],
            [0.6795633065306128, -0.32472157983743377],
        ]
    )
    b = np.array([-148.81517251945, 49.55655804047189, -34.36408383873102])
    code, u, slack = _solve(u_hat, L, b, np.full(2, -INF), np.full(2, INF))
    assert code == activeset.OPTIMAL and slack <= 1e-9
    reference = DaqpQP(2).solve(QP(u_hat, L, b, None, None))
    np.testing.assert_allclose(u, reference.u, atol=1e-8)


@pytest.mark.parametrize("scale", [1.0, 100.0, 300.0])
def test_rows_through_a_box_corner_at_ctrl_scales(rng: np.random.Generator, scale: float) -> None:
    """Rows through a corner of the box (degenerate vertices), ctrl up to ``scale``: every one
    is solved, as DAQP solves it."""
    for _ in range(300):
        n, m = int(rng.integers(2, 5)), int(rng.integers(2, 10))
        lo, hi = -scale * np.ones(n), scale * np.ones(n)
        corner = np.where(rng.random(n) < 0.5, lo, hi)
        L = rng.normal(size=(m, n))
        b = L @ corner
        u_hat = corner + scale * rng.normal(size=n)
        code, u, _ = _solve(u_hat, L, b, lo, hi)
        reference = DaqpQP(n).solve(QP(u_hat, L, b, lo, hi))
        if code == activeset.OPTIMAL:
            np.testing.assert_allclose(u, reference.u, atol=1e-7 * scale)
        else:  # left to DAQP, never wrongly: only where DAQP too finds the rows hard
            assert code == activeset.NOT_CONVERGED or not reference.feasible


def test_a_skipped_row_is_missed_by_at_most_its_roundoff_band() -> None:
    """Two nearly opposite rows at ctrl 100 (found in review): the second cannot be reached and
    is skipped, missed by 1.5e-7 = 1.5e-9 of its scale; OPTIMAL then means that band, so the
    filter's kernel, whose answers must hold within FEASIBILITY_TOL, hands it to DAQP."""
    eps, x0, y, v = 5e-8, 100.0, 100.0, 1.5e-7
    L = np.array([[1.0, 0.0], [-math.cos(eps), -math.sin(eps)]])
    b = np.array([x0, -(x0 + y * eps - v)])
    code, u, slack = _solve(np.array([x0 - 1.0, y]), L, b, np.full(2, -INF), np.full(2, INF))
    assert code == activeset.OPTIMAL
    scale = 1.0 + abs(b[1]) + np.abs(L[1] * u).sum()
    assert kernels.FEASIBILITY_TOL < slack <= activeset.ROUNDOFF_TOL * scale


def test_an_infinite_or_overflowing_row_is_never_met() -> None:
    """b = inf, or a right-hand side that overflows when the row is scaled to unit norm (found
    in review: an uncapped scale let them pass)."""
    u = np.empty(2)
    assert (
        activeset.solve_unit_rows(np.zeros(2), np.array([[1.0, 0.0]]), np.array([INF]), u)
        == activeset.INFEASIBLE
    )
    code, _, _ = _solve(
        np.zeros(2), np.array([[1e-11, 0.0], [0.0, 1.0]]), np.array([1e300, 0.0]),
        np.full(2, -INF), np.full(2, INF),
    )  # fmt: skip
    assert code == activeset.INFEASIBLE


def test_infeasible_rows_are_reported() -> None:
    L = np.array([[1.0, 0.0], [-1.0, 0.0]])
    code, _, _ = _solve(np.zeros(2), L, np.array([1.0, 0.0]), np.full(2, -INF), np.full(2, INF))
    assert code == activeset.INFEASIBLE
    # a row the box cannot meet
    code, _, _ = _solve(
        np.zeros(2), np.array([[1.0, 1.0]]), np.array([3.0]), np.full(2, -1.0), np.full(2, 1.0)
    )
    assert code == activeset.INFEASIBLE


def test_zero_rows_erratum_5() -> None:
    """L = 0 (erratum 5): met by every u when b ≤ 0 (and ignored), by none when b > 0."""
    L = np.array([[0.0, 0.0], [1.0, 0.0]])
    code, u, _ = _solve(np.zeros(2), L, np.array([-1.0, 1.0]), np.full(2, -INF), np.full(2, INF))
    assert code == activeset.OPTIMAL
    np.testing.assert_allclose(u, [1.0, 0.0])
    code, _, _ = _solve(np.zeros(2), L, np.array([0.5, 1.0]), np.full(2, -INF), np.full(2, INF))
    assert code == activeset.INFEASIBLE


def test_a_nan_row_is_never_met() -> None:
    code, _, slack = _solve(
        np.zeros(2), np.array([[1.0, np.nan]]), np.array([1.0]), np.full(2, -INF), np.full(2, INF)
    )
    assert code == activeset.INFEASIBLE and slack == math.inf


@settings(max_examples=200, deadline=None)
@given(
    st.integers(1, 6),
    st.integers(1, 20),
    st.integers(0, 2**32 - 1),
)
def test_kkt_holds_at_every_answer(n: int, m: int, seed: int) -> None:
    """Optimality without a reference: the answer meets every row and bound, and û − u is a
    non-negative combination of the active normals (least squares on them has residual ~0)."""
    rng = np.random.default_rng(seed)
    u_hat, L, b, lo, hi = _random_feasible(rng, n, m, degenerate=bool(seed % 2), boxed=True)
    code, u, slack = _solve(u_hat, L, b, lo, hi)
    assert code == activeset.OPTIMAL and slack <= 1e-9
    scale = np.linalg.norm(L, axis=1)
    A = np.vstack([L / scale[:, None], np.eye(n), -np.eye(n)])
    rhs = np.concatenate([b / scale, lo, -hi])
    gap = A @ u - rhs
    assert np.all(gap >= -1e-9)
    active = gap <= 1e-9
    if not np.any(active):
        np.testing.assert_allclose(u, u_hat, atol=1e-12)
        return
    # u − û = Aᵀ_active λ with λ ≥ 0 (the gradient of ½‖u − û‖² is u − û)
    lam, *_ = np.linalg.lstsq(A[active].T, u - u_hat, rcond=None)
    np.testing.assert_allclose(A[active].T @ lam, u - u_hat, atol=1e-7)
    # λ need not be unique at a degenerate vertex: then the residual check above is the claim
    if np.linalg.matrix_rank(A[active]) == int(active.sum()):
        assert np.all(lam >= -1e-7)


EIGHT = [Sphere((x, y), r) for x, y, r in [
    (0.0, -2.0, 0.2), (-0.5, -2.18, 0.11), (0.6, -1.7, 0.15), (1.2, -1.2, 0.2),
    (-1.3, -1.0, 0.15), (0.3, 1.8, 0.2), (-1.6, 0.4, 0.12), (1.7, 0.6, 0.18),
]]  # fmt: skip


def test_the_filters_compiled_rows_agree_with_daqp(
    arm_model: mujoco.MjModel, rng: np.random.Generator
) -> None:
    """Eight spheres and the ctrl box, continuous: the compiled path (rows and QP in one
    kernel) gives DAQP's answer through qpsolvers, and falls back to DAQP's best effort where the
    rows cannot all hold."""
    bounds = (np.full(2, -0.3), np.full(2, 0.3))  # tight: some states cannot be saved
    compiled = CBFFilter(arm_model, EIGHT, ctrl_bounds=bounds, time_headway=0.5, alpha=2.0)
    general = CBFFilter(
        arm_model, EIGHT, ctrl_bounds=bounds, time_headway=0.5, alpha=2.0, solver="daqp"
    )
    data = mujoco.MjData(arm_model)
    solvers: dict[str, int] = {}
    for _ in range(400):
        data.qpos[:] = rng.uniform(-np.pi, np.pi, 2)
        data.qvel[:] = rng.uniform(-3.0, 3.0, 2)
        mujoco.mj_forward(arm_model, data)
        u_hat = rng.uniform(-0.3, 0.3, 2)
        a, b = compiled.filter(data, u_hat), general.filter(data, u_hat)
        solvers[a.solver] = solvers.get(a.solver, 0) + 1
        assert a.feasible == b.feasible and a.status == b.status
        assert a.h == pytest.approx(b.h, abs=1e-12) and a.V == pytest.approx(b.V, abs=1e-12)
        assert a.nearest == b.nearest
        assert np.all(np.isfinite(a.u))
        if a.solver != "daqp":  # solved here (feasible unless V < 0 already): DAQP's answer
            np.testing.assert_allclose(a.u, b.u, atol=1e-7)
        elif b.feasible:  # round-off stopped the active set (nearly dependent rows): DAQP's
            np.testing.assert_allclose(a.u, b.u, atol=1e-7)
        else:  # the rows cannot all hold: DAQP's best effort, and said so
            assert not a.feasible and a.slack > 0.0
    assert solvers.get("active_set", 0) > 20 and solvers.get("nominal", 0) > 20
    assert solvers.get("daqp", 0) > 5  # the fallback was exercised
