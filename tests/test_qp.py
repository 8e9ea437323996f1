"""The QP of Eq. 15: closed forms against QP solvers, bounds, infeasibility, erratum 5."""

from __future__ import annotations

import numpy as np
import pytest
import qpsolvers

from mjcbf.safety.qp import (
    QP,
    DaqpQP,
    OsqpQP,
    QpsolversQP,
    build_qp,
    project_halfspace,
    project_halfspace_box,
    row_slack,
)

REFERENCE_SOLVER = "quadprog" if "quadprog" in qpsolvers.available_solvers else "daqp"


def _reference(qp: QP) -> np.ndarray:
    nu = qp.u_nominal.shape[0]
    x = qpsolvers.solve_qp(
        np.eye(nu), -qp.u_nominal, -qp.L, -qp.b, lb=qp.lo, ub=qp.hi, solver=REFERENCE_SOLVER
    )
    assert x is not None
    return np.asarray(x)


def _random_row(rng: np.random.Generator, nu: int) -> tuple[np.ndarray, np.ndarray, float]:
    u_hat = rng.normal(size=nu)
    L = rng.normal(size=nu)
    b = float(L @ u_hat + abs(rng.normal()))  # the nominal violates the row
    return u_hat, L, b


def test_closed_form_equals_a_qp_solver(rng: np.random.Generator) -> None:
    for nu in (1, 2, 3, 7):
        for _ in range(50):
            u_hat, L, b = _random_row(rng, nu)
            sol = project_halfspace(u_hat, L, b)
            expected = _reference(build_qp(u_hat, L, np.array([b]), None, None))
            np.testing.assert_allclose(sol.u, expected, atol=1e-8)
            assert sol.feasible and float(L @ sol.u) == pytest.approx(b, abs=1e-12)


def test_closed_form_with_box_equals_a_qp_solver(rng: np.random.Generator) -> None:
    checked_infeasible = 0
    for nu in (1, 2, 3, 6):
        for _ in range(200):
            u_hat, L, b = _random_row(rng, nu)
            u_hat *= 2.0
            lo, hi = -rng.uniform(0.2, 2.0, nu), rng.uniform(0.2, 2.0, nu)
            sol = project_halfspace_box(u_hat, L, b, lo, hi)
            assert np.all(sol.u >= lo) and np.all(sol.u <= hi)
            max_reach = float(np.sum(np.where(L > 0, L * hi, L * lo)))
            if max_reach < b:
                assert not sol.feasible and sol.slack == pytest.approx(b - max_reach)
                checked_infeasible += 1
                continue
            expected = _reference(build_qp(u_hat, L, np.array([b]), lo, hi))
            np.testing.assert_allclose(sol.u, expected, atol=1e-8)
            assert sol.feasible
    assert checked_infeasible > 10  # both branches were exercised


def test_safe_nominal_comes_back_unchanged(rng: np.random.Generator) -> None:
    u_hat = rng.normal(size=3)
    L = rng.normal(size=3)
    b = float(L @ u_hat) - 0.1
    np.testing.assert_array_equal(project_halfspace(u_hat, L, b).u, u_hat)
    lo, hi = np.full(3, -5.0), np.full(3, 5.0)
    np.testing.assert_array_equal(project_halfspace_box(u_hat, L, b, lo, hi).u, u_hat)


@pytest.mark.parametrize("name", ["daqp", "osqp"])
def test_several_rows_and_bounds_equal_a_qp_solver(name: str, rng: np.random.Generator) -> None:
    nu, m = 3, 5
    solver = DaqpQP(nu) if name == "daqp" else OsqpQP(nu, m, bounded=True)
    for _ in range(30):
        u_hat = rng.normal(size=nu) * 2
        L = rng.normal(size=(m, nu))
        b = L @ rng.uniform(-0.5, 0.5, nu) - rng.uniform(0, 0.5, m)  # feasible inside the box
        lo, hi = np.full(nu, -1.0), np.full(nu, 1.0)
        qp = build_qp(u_hat, L, b, lo, hi)
        sol = solver.solve(qp)
        assert sol.feasible
        np.testing.assert_allclose(sol.u, _reference(qp), atol=1e-6)
        assert np.all(L @ sol.u >= b - 1e-7) and np.all(np.abs(sol.u) <= 1.0)


def test_infeasible_rows_give_finite_best_effort_and_say_so() -> None:
    u_hat = np.array([0.0, 0.0])
    L = np.array([[1.0, 0.0], [-1.0, 0.0]])
    b = np.array([0.5, 0.5])  # u1 ≥ 0.5 and u1 ≤ −0.5: impossible
    qp = build_qp(u_hat, L, b, np.full(2, -1.0), np.full(2, 1.0))
    for solver in (DaqpQP(2), OsqpQP(2, 2, bounded=True), QpsolversQP(REFERENCE_SOLVER)):
        sol = solver.solve(qp)
        assert np.all(np.isfinite(sol.u)) and not sol.feasible
        assert sol.slack == pytest.approx(row_slack(qp, sol.u)) and sol.slack >= 0.5 - 1e-6


def test_bounds_too_tight_for_one_row_give_the_best_corner() -> None:
    sol = project_halfspace_box(
        np.zeros(2), np.array([1.0, -2.0]), 5.0, np.full(2, -1.0), np.full(2, 1.0)
    )
    np.testing.assert_array_equal(sol.u, [1.0, -1.0])
    assert not sol.feasible and sol.slack == pytest.approx(2.0)


def test_erratum5_zero_L_is_handled_without_dividing_by_it() -> None:
    u_hat = np.array([0.3, -0.2])
    with np.errstate(all="raise"):  # any division by ‖L‖ = 0 would raise here
        bad = project_halfspace(u_hat, np.zeros(2), 0.4)
        good = project_halfspace(u_hat, np.zeros(2), -0.4)
        boxed = project_halfspace_box(u_hat, np.zeros(2), 0.4, -np.ones(2), np.ones(2))
    np.testing.assert_array_equal(bad.u, u_hat)
    assert not bad.feasible and bad.slack == pytest.approx(0.4)
    assert good.feasible and good.slack == 0.0
    assert not boxed.feasible and np.all(np.isfinite(boxed.u))


def test_daqp_does_not_accept_a_row_missed_by_its_default_tolerance() -> None:
    # From the `paper` run: the h̃ row is missed by 2e-7 at û, the V row (1e-5 the size) holds.
    # With DAQP's default primal_tol (1e-6) û came back and the step was reported infeasible.
    L = np.array([[5.95548028e-02, -2.22502313e-01], [1.65337743e-05, -6.17911000e-05]])
    b = np.array([-9.25992145e-05, -8.82722353e-02])
    qp = build_qp(np.array([-0.00052676, 0.00027613]), L, b, -np.ones(2), np.ones(2))
    assert row_slack(qp, qp.u_nominal) > 1e-7
    sol = DaqpQP(2).solve(qp)
    assert sol.feasible and sol.slack <= 1e-12
    np.testing.assert_allclose(sol.u, _reference(qp), atol=1e-10)
