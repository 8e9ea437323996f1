"""CBFFilter: the CBF row holds after filtering, several obstacles, bounds, infeasibility."""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mjcbf.envs.model import ArmParameters, build_model
from mjcbf.errors import InvalidActionError, InvalidParameterError, UnknownNameError
from mjcbf.safety import CBFFilter, HalfSpace, Sphere
from mjcbf.safety.conditions import SampledCondition

MODEL = build_model(ArmParameters(gravity=9.81))
# the paper's unbounded torques (ctrl_bounds=None needs actuators that MuJoCo does not clamp)
FREE = build_model(ArmParameters(gravity=9.81, ctrl_limited=False))
OBSTACLE = Sphere((0.0, -2.0), 0.2)
angles = st.floats(-np.pi, np.pi, allow_nan=False)
speeds = st.floats(-2.0, 2.0, allow_nan=False)
torques = st.floats(-1.0, 1.0, allow_nan=False)


def _at(model: mujoco.MjModel, q: np.ndarray, qd: np.ndarray) -> mujoco.MjData:
    data = mujoco.MjData(model)
    data.qpos[:], data.qvel[:] = q, qd
    mujoco.mj_forward(model, data)
    return data


@settings(max_examples=200, deadline=None)
@given(q1=angles, q2=angles, qd1=speeds, qd2=speeds, u1=torques, u2=torques)
def test_filtered_action_satisfies_the_cbf_row(
    q1: float, q2: float, qd1: float, qd2: float, u1: float, u2: float
) -> None:
    cbf = CBFFilter(FREE, [OBSTACLE], ctrl_bounds=None)
    data = _at(FREE, np.array([q1, q2]), np.array([qd1, qd2]))
    (row,) = cbf.rows(data)
    if row.h < 0.0:  # the property is stated on the safe set h̃ ≥ 0
        return
    result = cbf.filter(data, np.array([u1, u2]))
    assert np.all(np.isfinite(result.u))
    if result.feasible:
        assert row.L @ result.u + row.a + row.h >= -1e-9  # α(h̃) = 1·h̃
    else:  # only inside already (V < 0), or where ‖L‖ ≈ 0 (erratum 5): no ctrl changes dh̃/dt
        assert row.V < 0.0 or float(row.L @ row.L) <= 1e-12


def test_safe_nominal_is_returned_unchanged() -> None:
    horizontal = build_model(ArmParameters(gravity=0.0))
    cbf = CBFFilter(horizontal, [OBSTACLE])
    data = _at(horizontal, np.array([0.5, 0.3]), np.zeros(2))  # far from the obstacle, at rest
    u_hat = np.array([0.01, -0.02])
    result = cbf.filter(data, u_hat)
    np.testing.assert_array_equal(result.u, u_hat)
    assert not result.active and result.status == "nominal" and result.correction == 0.0


def test_several_obstacles_all_hold_within_bounds(rng: np.random.Generator) -> None:
    obstacles: list[Sphere | HalfSpace] = [
        Sphere((0.0, -2.0), 0.2),
        Sphere((1.2, -1.2), 0.2),
        HalfSpace((0.0, 1.0), -1.95),
    ]
    cbf = CBFFilter(MODEL, obstacles, ctrl_bounds=(np.full(2, -0.5), np.full(2, 0.5)))
    checked = 0
    for _ in range(200):
        data = _at(MODEL, rng.uniform(-np.pi, np.pi, 2), rng.uniform(-1, 1, 2))
        rows = cbf.rows(data)
        if min(row.h for row in rows) < 0.0:
            continue
        result = cbf.filter(data, rng.uniform(-0.5, 0.5, 2) * 2)
        assert np.all(np.abs(result.u) <= 0.5)
        if result.feasible:
            for row in rows:
                assert row.L @ result.u + row.a + row.h >= -1e-6
            checked += result.active
    assert checked > 5  # the filter had to act on several of these states


def test_infeasible_bounds_give_finite_u_and_feasible_false() -> None:
    cbf = CBFFilter(MODEL, [OBSTACLE], ctrl_bounds=(np.full(2, -1e-4), np.full(2, 1e-4)))
    # tip just outside the obstacle, falling into it fast: 0.1 mN m cannot stop it
    data = _at(MODEL, np.array([-np.pi / 2 - 0.12, 0.0]), np.array([3.0, 0.0]))
    result = cbf.filter(data, np.zeros(2))
    assert np.all(np.isfinite(result.u)) and not result.feasible
    assert result.status == "infeasible" and result.slack > 0.0


def test_solver_can_be_chosen_by_name_and_agrees(rng: np.random.Generator) -> None:
    obstacles = [Sphere((0.0, -2.0), 0.2), Sphere((1.2, -1.2), 0.2)]
    by_osqp = CBFFilter(MODEL, obstacles, solver="osqp")
    by_daqp = CBFFilter(MODEL, obstacles, solver="daqp")
    for _ in range(50):
        data = _at(MODEL, rng.uniform(-np.pi, np.pi, 2), rng.uniform(-1, 1, 2))
        u_hat = rng.uniform(-1, 1, 2)
        a, b = by_osqp.filter(data, u_hat), by_daqp.filter(data, u_hat)
        if a.feasible and b.feasible:
            np.testing.assert_allclose(a.u, b.u, atol=1e-6)


def test_bad_arguments_are_refused_with_their_valid_range() -> None:
    with pytest.raises(InvalidParameterError, match=r"time_headway must be a finite number > 0"):
        CBFFilter(MODEL, [OBSTACLE], time_headway=0.0)
    with pytest.raises(InvalidParameterError, match=r"alpha must be a gain > 0 \[1/s\]"):
        CBFFilter(MODEL, [OBSTACLE], alpha=-1.0)
    with pytest.raises(InvalidParameterError, match=r"at least one Sphere, HalfSpace or Geom"):
        CBFFilter(MODEL, [])
    with pytest.raises(InvalidParameterError, match=r"Sphere radius must be a finite number > 0"):
        Sphere((0.0, 0.0), -1.0)
    with pytest.raises(UnknownNameError, match=r"unknown or uninstalled QP solver 'cplex9'"):
        CBFFilter(MODEL, [OBSTACLE], solver="cplex9")
    with pytest.raises(InvalidParameterError, match=r"discretization must be one of"):
        CBFFilter(MODEL, [OBSTACLE], discretization="euler")


def test_bad_nominal_action_is_refused() -> None:
    cbf = CBFFilter(MODEL, [OBSTACLE])
    data = _at(MODEL, np.zeros(2), np.zeros(2))
    with pytest.raises(InvalidActionError, match="u_nominal must be 2 finite numbers"):
        cbf.filter(data, np.array([np.nan, 0.0]))


def test_class_k_callable_alpha_is_used() -> None:
    data = _at(FREE, np.array([-np.pi / 2 - 0.3, 0.0]), np.array([1.0, 0.0]))
    cubic = CBFFilter(FREE, [OBSTACLE], alpha=lambda h: 5.0 * h**3, ctrl_bounds=None)
    qp, _ = cubic.build_qp(data, np.zeros(2))
    rows = cubic.rows(data)
    assert qp.b[0] == pytest.approx(-(rows[0].a + 5.0 * rows[0].h ** 3))


def test_sampled_data_row_predicts_the_next_step(rng: np.random.Generator) -> None:
    """h̃ after one RK4 step equals the sampled-data row's affine prediction.

    The prediction is exact up to the curvature of the RK4 step in u: the error is second order
    in the distance Δu from the linearization point. Measured over 200 random states (|q̇| ≤ 2
    rad/s, |Δu| ≤ 0.3, i.e. 30 N m): at most 1.2e-4 m per ctrl² for h̃, 1.7e-8 m per ctrl² for V;
    the tolerances are 3e-4 and 5e-8 per ctrl², plus round-off."""
    cbf = CBFFilter(MODEL, [OBSTACLE, Sphere((1.0, 0.5), 0.3)], discretization="sampled")
    assert isinstance(cbf.condition, SampledCondition)
    pred = cbf.condition.prediction
    for _ in range(20):
        data = _at(MODEL, rng.uniform(-np.pi, np.pi, 2), rng.uniform(-2, 2, 2))
        u_ref = rng.uniform(-1, 1, 2)
        prediction = pred.linearize(data, u_ref)
        h0, G = prediction.h, prediction.dh_du
        u = np.clip(u_ref + rng.uniform(-0.3, 0.3, 2), -1, 1)
        nxt = mujoco.MjData(MODEL)
        mujoco.mj_copyData(nxt, MODEL, data)
        nxt.ctrl[:] = u
        mujoco.mj_step(MODEL, nxt)
        mujoco.mj_forward(MODEL, nxt)
        actual = [row.h for row in cbf.rows(nxt)]
        du2 = float(np.sum((u - u_ref) ** 2))
        np.testing.assert_allclose(h0 + G @ (u - u_ref), actual, rtol=0, atol=3e-4 * du2 + 1e-10)
        distances = [row.V for row in cbf.rows(nxt)]
        V_pred = prediction.V + prediction.dV_du @ (u - u_ref)
        np.testing.assert_allclose(V_pred, distances, rtol=0, atol=5e-8 * du2 + 1e-12)


def test_erratum3_alpha_acts_on_h_tilde_not_on_V() -> None:
    cbf = CBFFilter(FREE, [OBSTACLE], alpha=2.0, ctrl_bounds=None)
    data = _at(FREE, np.array([-np.pi / 2 - 0.3, 0.0]), np.array([0.8, 0.0]))  # V̇ ≠ 0
    qp, _ = cbf.build_qp(data, np.zeros(2))
    (row,) = cbf.rows(data)
    assert abs(row.h - row.V) > 0.1  # h̃ and V differ here
    assert qp.b[0] == pytest.approx(-(row.a + 2.0 * row.h))
    assert qp.b[0] != pytest.approx(-(row.a + 2.0 * row.V))


def test_erratum4_the_row_constrains_dh_dt_and_so_depends_on_u() -> None:
    # As printed, Eq. 15 constrains h̃ + α(h̃) ≥ 0, which no choice of τ can change. The
    # filter's row is dh̃/dt + α(h̃) = L u + a + α(h̃) ≥ 0 (Definition 1), and L ≠ 0 here.
    cbf = CBFFilter(FREE, [OBSTACLE], ctrl_bounds=None)
    data = _at(FREE, np.array([-np.pi / 2 - 0.2, 0.0]), np.array([1.0, 0.0]))
    (row,) = cbf.rows(data)
    assert np.linalg.norm(row.L) > 0.1
    result = cbf.filter(data, np.zeros(2))
    assert result.active and row.L @ result.u + row.a + row.h == pytest.approx(0.0, abs=1e-9)


def test_erratum5_singular_arm_with_L_zero_is_handled() -> None:
    # Arm stretched straight down at the obstacle's centre: Jᵀn = 0, so L = 0 and no torque
    # changes dh̃/dt. The filter must neither divide by ‖L‖ nor pretend to be feasible.
    horizontal = build_model(ArmParameters(gravity=0.0, ctrl_limited=False))
    cbf = CBFFilter(horizontal, [Sphere((0.0, -2.5), 0.2)], ctrl_bounds=None)
    data = _at(horizontal, np.array([-np.pi / 2, 0.0]), np.array([0.0, 0.0]))
    (row,) = cbf.rows(data)
    assert float(row.L @ row.L) < 1e-20
    with np.errstate(all="raise"):
        result = cbf.filter(data, np.array([0.3, -0.1]))
    assert np.all(np.isfinite(result.u))
    # here a + α(h̃) = 0.3 > 0: û is safe and comes back
    assert result.feasible and result.status == "nominal"
    # the same singular pose with the tip 0.1 m inside an obstacle: h̃ < 0 and nothing can help
    inside = CBFFilter(horizontal, [Sphere((0.0, -2.1), 0.2)], ctrl_bounds=None)
    with np.errstate(all="raise"):
        result = inside.filter(data, np.array([0.3, -0.1]))
    assert np.all(np.isfinite(result.u)) and not result.feasible
    assert result.status == "infeasible" and result.slack == pytest.approx(0.1)


def test_pd_controller_is_eq5_at_the_current_state() -> None:
    from mjcbf.envs import analytic
    from mjcbf.safety import PDController

    euler = build_model(ArmParameters(gravity=9.81, integrator="euler"))
    pd = PDController(euler, reference=(-np.pi / 2, 0.0), kp=0.1, kd=0.05)
    data = _at(euler, np.array([0.3, -0.4]), np.array([2.0, 1.0]))
    for _ in range(10):  # with Euler, data.qM still belongs to the state before the last step
        mujoco.mj_step(euler, data)
    q, qd = data.qpos.copy(), data.qvel.copy()
    M = analytic.mass_matrix(q, 1.0, 1.0, 1.0, 1.0)
    tau = M @ (0.1 * (np.array([-np.pi / 2, 0.0]) - q) - 0.05 * qd)
    np.testing.assert_allclose(pd(data) * 100.0, tau, rtol=0, atol=1e-8)  # ctrl = τ / gear


def test_explicit_bounds_may_leave_some_ctrl_unbounded() -> None:
    cbf = CBFFilter(FREE, [OBSTACLE], ctrl_bounds=([-1.0, -np.inf], [1.0, np.inf]))
    assert cbf.bounds is not None and np.isinf(cbf.bounds[1][1])
    data = _at(FREE, np.array([-np.pi / 2 - 0.3, 0.2]), np.array([1.0, -0.5]))
    result = cbf.filter(data, np.array([-1.0, 3.0]))
    assert result.feasible and result.active and abs(result.u[0]) <= 1.0


def test_the_result_does_not_alias_the_nominal_action() -> None:
    cbf = CBFFilter(MODEL, [OBSTACLE, Sphere((1.0, 0.5), 0.3)])
    data = _at(MODEL, np.array([0.5, 0.3]), np.zeros(2))
    u_hat = np.array([0.0, 0.0])
    result = cbf.filter(data, u_hat)
    u_hat[:] = 7.0
    assert result.u is not u_hat and np.all(result.u != 7.0)


def test_non_finite_states_and_alpha_values_never_pass_as_safe() -> None:
    """Issue 12: a NaN in qvel gives a finite best effort with feasible=False (every path); an
    α that returns NaN raises an error naming α; a point already inside is never feasible."""
    variants: list[tuple[mujoco.MjModel, dict[str, Any]]] = [
        (FREE, {"ctrl_bounds": None}),  # the compiled one-row path
        (MODEL, {"discretization": "sampled"}),
        (MODEL, {}),  # one row, ctrl box
    ]
    for model, kwargs in variants:
        cbf = CBFFilter(model, [OBSTACLE], **kwargs)
        data = _at(model, np.array([-np.pi / 2 - 0.3, 0.0]), np.array([np.nan, 0.0]))
        result = cbf.filter(data, np.array([0.5, -0.5]))
        assert np.all(np.isfinite(result.u)) and not result.feasible, kwargs
        assert result.status == "infeasible"
    nan_alpha = CBFFilter(FREE, [OBSTACLE], alpha=lambda h: float("nan"), ctrl_bounds=None)
    data = _at(FREE, np.array([-np.pi / 2 - 0.3, 0.0]), np.array([1.0, 0.0]))
    with pytest.raises(InvalidParameterError, match=r"alpha returned nan for h̃ = "):
        nan_alpha.filter(data, np.zeros(2))
    for model, kwargs in variants[:2]:
        inside = _at(model, np.array([-np.pi / 2, 0.0]), np.zeros(2))  # the tip at the centre
        result = CBFFilter(model, [OBSTACLE], **kwargs).filter(inside, np.zeros(2))
        assert result.V < 0.0 and not result.feasible and result.status == "infeasible"
