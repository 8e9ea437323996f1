"""The MJCF arm against the paper's formulas (Sec. 4.1, Eqs. 17-20) and against itself by
finite differences; errata 1 and 2 are shown here, not asserted by hand."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from mjcbf.envs import analytic
from mjcbf.envs.model import ArmParameters, build_model
from mjcbf.errors import InvalidParameterError, MjcbfError, UnknownNameError

N_STATES = 50


def _set_state(model: mujoco.MjModel, data: mujoco.MjData, q: np.ndarray, qd: np.ndarray) -> None:
    data.qpos[:] = q
    data.qvel[:] = qd
    mujoco.mj_forward(model, data)


def _random_states(rng: np.random.Generator) -> list[tuple[np.ndarray, np.ndarray]]:
    return [(rng.uniform(-np.pi, np.pi, 2), rng.uniform(-3, 3, 2)) for _ in range(N_STATES)]


def test_mass_matrix_equals_point_mass_formula(rng: np.random.Generator) -> None:
    params = ArmParameters(m1=1.3, m2=0.7, l1=1.1, l2=0.8)
    model = build_model(params)
    data = mujoco.MjData(model)
    M = np.zeros((2, 2))
    worst = 0.0
    for q, qd in _random_states(rng):
        _set_state(model, data, q, qd)
        mujoco.mj_fullM(model, data, M)
        expected = analytic.mass_matrix(q, params.m1, params.m2, params.l1, params.l2)
        worst = max(worst, float(np.max(np.abs(M - expected))))
    assert worst < 1e-6


def test_bias_force_equals_coriolis_plus_gravity(
    arm_params: ArmParameters, rng: np.random.Generator
) -> None:
    model = build_model(arm_params)
    data = mujoco.MjData(model)
    p = arm_params
    for q, qd in _random_states(rng):
        _set_state(model, data, q, qd)
        expected = analytic.bias_force(q, qd, p.m1, p.m2, p.l1, p.l2, p.gravity)
        np.testing.assert_allclose(data.qfrc_bias, expected, atol=1e-6)


def test_forward_kinematics_equals_eq19(
    arm_model: mujoco.MjModel, rng: np.random.Generator
) -> None:
    data = mujoco.MjData(arm_model)
    site = arm_model.site("end_effector").id
    for q, qd in _random_states(rng):
        _set_state(arm_model, data, q, qd)
        np.testing.assert_allclose(
            data.site_xpos[site, :2], analytic.forward_kinematics(q, 1, 1), atol=1e-12
        )
        assert data.site_xpos[site, 2] == 0.0


def test_erratum1_elbow_height_is_L1_S1_not_L1_S2(
    arm_model: mujoco.MjModel, rng: np.random.Generator
) -> None:
    data = mujoco.MjData(arm_model)
    elbow = arm_model.body("link2").id
    mismatches = 0
    for q, qd in _random_states(rng):
        _set_state(arm_model, data, q, qd)
        np.testing.assert_allclose(
            data.xpos[elbow, :2], analytic.elbow_position(q, 1.0), atol=1e-12
        )
        printed = analytic.elbow_position_as_printed(q, 1.0)
        mismatches += not np.allclose(data.xpos[elbow, :2], printed, atol=1e-3)
    assert mismatches == N_STATES  # the printed y1 = L1 S2 misses the elbow at every random q


def test_site_jacobian_equals_eq20(arm_model: mujoco.MjModel, rng: np.random.Generator) -> None:
    data = mujoco.MjData(arm_model)
    site = arm_model.site("end_effector").id
    jacp = np.zeros((3, 2))
    for q, qd in _random_states(rng):
        _set_state(arm_model, data, q, qd)
        mujoco.mj_jacSite(arm_model, data, jacp, None, site)
        np.testing.assert_allclose(jacp[:2], analytic.jacobian(q, 1.0, 1.0), atol=1e-12)


def _jac_dot_qdot(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    site = model.site("end_effector").id
    jacdot = np.zeros((3, model.nv))
    mujoco.mj_jacDot(model, data, jacdot, None, data.site_xpos[site], model.site_bodyid[site])
    return jacdot[:2] @ data.qvel


def test_erratum2_jacdot_equals_corrected_eq20_and_finite_difference(
    rng: np.random.Generator,
) -> None:
    params = ArmParameters(l1=1.2, l2=0.9)
    model = build_model(params)
    data = mujoco.MjData(model)
    worst_corrected, printed_misses, h = 0.0, 0, 1e-6
    for q, qd in _random_states(rng):
        _set_state(model, data, q, qd)
        mj = _jac_dot_qdot(model, data)
        corrected = analytic.jacobian_dot_qdot(q, qd, params.l1, params.l2)
        worst_corrected = max(worst_corrected, float(np.max(np.abs(mj - corrected))))
        # central difference of J(q(t)) q̇ along q̇ (q̇ fixed): d/dt J = (J(q + h q̇) − J(q − h q̇)) / 2h
        J_plus = analytic.jacobian(q + h * qd, params.l1, params.l2)
        J_minus = analytic.jacobian(q - h * qd, params.l1, params.l2)
        np.testing.assert_allclose(mj, (J_plus - J_minus) @ qd / (2 * h), atol=1e-6)
        printed = analytic.jacobian_dot_qdot_as_printed(q, qd, params.l1, params.l2)
        printed_misses += not np.allclose(mj, printed, atol=1e-3)
    assert worst_corrected < 1e-9
    assert printed_misses == N_STATES  # the printed d1, d2 disagree with MuJoCo at every state


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"m1": -1.0}, "m1 must be a finite number > 0 [kg], got -1.0"),
        ({"m2": 0.0}, "m2 must be a finite number > 0 [kg], got 0.0"),
        ({"l1": -0.5}, "l1 must be a finite number > 0 [m], got -0.5"),
        ({"l2": float("nan")}, "l2 must be a finite number > 0 [m], got nan"),
        ({"obstacle_radius": 0.0}, "obstacle_radius must be a finite number > 0 [m], got 0.0"),
        ({"timestep": -1e-3}, "timestep must be a finite number > 0 [s], got -0.001"),
        (
            {"gravity": -9.81},
            "gravity must be a finite number >= 0 [m/s^2] (it acts along -y), got -9.81",
        ),
    ],
)
def test_bad_parameters_raise_with_the_valid_range(kwargs: dict[str, float], message: str) -> None:
    with pytest.raises(InvalidParameterError) as err:
        ArmParameters(**kwargs)  # type: ignore[arg-type]
    assert str(err.value) == message
    assert isinstance(err.value, MjcbfError)


def test_unknown_integrator_lists_the_valid_ones() -> None:
    with pytest.raises(UnknownNameError) as err:
        ArmParameters(integrator="leapfrog")
    assert str(err.value) == (
        "unknown integrator 'leapfrog'; valid integrators: euler, implicit, implicitfast, rk4"
    )


def test_parameters_reach_the_compiled_model() -> None:
    params = ArmParameters(
        m1=2.0, m2=3.0, l1=1.5, l2=0.5, gravity=9.81, timestep=0.002, integrator="euler", gear=7.0
    )
    model = build_model(params)
    assert model.body("link1").mass[0] == 2.0 and model.body("link2").mass[0] == 3.0
    np.testing.assert_allclose(model.body("link2").pos, [1.5, 0, 0])
    np.testing.assert_allclose(model.site("end_effector").pos, [0.5, 0, 0])
    np.testing.assert_allclose(model.opt.gravity, [0, -9.81, 0])
    assert model.opt.timestep == 0.002
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    np.testing.assert_allclose(model.actuator_gear[:, 0], [7.0, 7.0])
    assert np.all(model.body_inertia[1:3] <= 1e-8)


def test_every_element_is_named(arm_model: mujoco.MjModel) -> None:
    for kind, count in (
        ("geom", arm_model.ngeom),
        ("body", arm_model.nbody),
        ("joint", arm_model.njnt),
    ):
        for i in range(1 if kind == "body" else 0, count):
            assert getattr(arm_model, kind)(i).name, f"{kind} {i} has no name"
    for i in range(arm_model.nu):
        assert arm_model.actuator(i).name
    assert arm_model.site(0).name == "end_effector"
    assert arm_model.camera(0).name == "overview"
    assert arm_model.vis.global_.offwidth >= 1280 and arm_model.vis.global_.offheight >= 720
    assert np.all(arm_model.geom_contype == 0) and np.all(arm_model.geom_conaffinity == 0)
