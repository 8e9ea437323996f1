"""MuJoCo quantities of the barrier: dh̃/dt = L u + a along the simulation, and model checks."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from mjcbf.envs import analytic
from mjcbf.envs.model import ArmParameters, build_model
from mjcbf.errors import UnknownNameError, UnsupportedModelError
from mjcbf.safety import CBFFilter, HalfSpace, PointDynamics, Sphere

# [s] step of the central difference: truncation O(H²) (measured 2e-7 here), round-off 1e-11
H = 5e-6


def _h_along(
    model: mujoco.MjModel, data: mujoco.MjData, cbf: CBFFilter, u: np.ndarray
) -> np.ndarray:
    """h̃ of every obstacle at t − H and t + H, integrating with ctrl u held (RK4, step H)."""
    out = []
    saved = model.opt.timestep
    try:
        for step in (-H, H):
            model.opt.timestep = step
            d = mujoco.MjData(model)
            d.qpos[:], d.qvel[:], d.act[:], d.ctrl[:] = data.qpos, data.qvel, data.act, u
            mujoco.mj_step(model, d)
            mujoco.mj_forward(model, d)
            out.append([row.h for row in cbf.rows(d)])
    finally:
        model.opt.timestep = saved
    return np.array(out)


def _check_derivative(
    model: mujoco.MjModel, cbf: CBFFilter, rng: np.random.Generator, n: int = 20
) -> float:
    data = mujoco.MjData(model)
    worst = 0.0
    for _ in range(n):
        data.qpos[:] = rng.uniform(-np.pi, np.pi, model.nq)
        data.qvel[:] = rng.uniform(-2, 2, model.nv)
        u = rng.uniform(-1, 1, model.nu)
        data.ctrl[:] = u
        mujoco.mj_forward(model, data)
        rows = cbf.rows(data)
        predicted = np.array([row.L @ u + row.a for row in rows])
        h_minus, h_plus = _h_along(model, data, cbf, u)
        measured = (h_plus - h_minus) / (2 * H)
        scale = max(1.0, float(np.max(np.abs(predicted))))
        worst = max(worst, float(np.max(np.abs(predicted - measured))) / scale)
    return worst


@pytest.mark.parametrize("gravity", [0.0, 9.81])
def test_dh_dt_equals_L_u_plus_a_on_the_arm(gravity: float, rng: np.random.Generator) -> None:
    model = build_model(ArmParameters(gravity=gravity))
    cbf = CBFFilter(
        model,
        [Sphere((0.3, -1.2), 0.25), HalfSpace((0.0, 1.0), -1.9), Sphere((0.5, 0.5, 0.0), 0.3)],
    )
    # the error halves twice per halving of H (pure truncation); 1e-6 leaves 4x room at H = 5 µs
    assert _check_derivative(model, cbf, rng) < 1e-6


def test_dh_dt_equals_L_u_plus_a_on_a_damped_3_link_chain(
    chain_model: mujoco.MjModel, rng: np.random.Generator
) -> None:
    cbf = CBFFilter(
        chain_model,
        [Sphere((0.6, 0.2, 0.4), 0.15), HalfSpace((0.0, 0.0, 1.0), 0.1)],
        point="tip",
    )
    assert not cbf.dynamics.actuators.constant or cbf.dynamics.actuators.has_bias
    assert _check_derivative(chain_model, cbf, rng) < 1e-6


def test_point_dynamics_matches_the_analytic_arm(rng: np.random.Generator) -> None:
    p = ArmParameters(gravity=9.81, m1=1.5, m2=0.5, gear=40.0)
    model = build_model(p)
    data = mujoco.MjData(model)
    dyn = PointDynamics(model, "end_effector")
    for _ in range(20):
        q, qd = rng.uniform(-np.pi, np.pi, 2), rng.uniform(-2, 2, 2)
        data.qpos[:], data.qvel[:] = q, qd
        mujoco.mj_forward(model, data)
        s = dyn.evaluate(data)
        J = analytic.jacobian(q, p.l1, p.l2)
        Minv = np.linalg.inv(analytic.mass_matrix(q, p.m1, p.m2, p.l1, p.l2))
        c = -analytic.bias_force(q, qd, p.m1, p.m2, p.l1, p.l2, p.gravity)
        np.testing.assert_allclose(s.p[:2], analytic.forward_kinematics(q, p.l1, p.l2), atol=1e-12)
        np.testing.assert_allclose(s.v[:2], J @ qd, atol=1e-12)
        np.testing.assert_allclose(
            s.jdot_qdot[:2], analytic.jacobian_dot_qdot(q, qd, 1, 1), atol=1e-9
        )
        np.testing.assert_allclose(s.JMinvB[:2], J @ Minv * p.gear, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(s.JMinvc[:2], J @ Minv @ c, rtol=1e-6, atol=1e-6)


def test_qfrc_applied_and_xfrc_applied_enter_c(arm_model: mujoco.MjModel) -> None:
    data = mujoco.MjData(arm_model)
    data.qpos[:] = [0.3, 0.4]
    data.qfrc_applied[:] = [0.5, -0.2]
    data.xfrc_applied[arm_model.body("link2").id, :3] = [0.0, 1.0, 0.0]
    mujoco.mj_forward(arm_model, data)
    s = PointDynamics(arm_model, "end_effector").evaluate(data)
    # with ctrl = 0 the tip acceleration is J q̈ + J̇ q̇ = J M⁻¹ c (q̇ = 0)
    jac = np.zeros((3, 2))
    mujoco.mj_jacSite(arm_model, data, jac, None, 0)
    np.testing.assert_allclose(s.JMinvc, jac @ data.qacc, atol=1e-9)
    assert np.linalg.norm(s.JMinvc) > 0.1


def test_unknown_point_lists_the_sites_and_bodies(arm_model: mujoco.MjModel) -> None:
    with pytest.raises(UnknownNameError) as err:
        PointDynamics(arm_model, "gripper")
    assert str(err.value) == (
        "unknown point 'gripper': it is neither a site nor a body of the model; "
        "sites: end_effector; bodies: link1, link2, obstacle, reference_link1, reference_link2"
    )


def test_a_body_can_be_the_point(arm_model: mujoco.MjModel) -> None:
    data = mujoco.MjData(arm_model)
    data.qpos[:] = [0.2, 0.5]
    mujoco.mj_forward(arm_model, data)
    s = PointDynamics(arm_model, "link2").evaluate(data)
    np.testing.assert_allclose(s.p[:2], analytic.elbow_position(data.qpos, 1.0), atol=1e-12)


@pytest.mark.parametrize(
    ("actuator", "message"),
    [
        (
            '<general joint="j" dyntype="filter" dynprm="0.1"/>',
            "actuator '#0' has activation dynamics (dyntype mjDYN_FILTER); the CBF needs "
            "force affine in ctrl: use motor, position, velocity or general actuators with "
            "dyntype='none'",
        ),
        (
            '<general joint="j" gaintype="affine" gainprm="1 1 0"/>',
            "actuator '#0' has gaintype mjGAIN_AFFINE; only fixed gains (gaintype='fixed') keep "
            "the force affine in ctrl",
        ),
    ],
)
def test_non_affine_actuators_are_refused(actuator: str, message: str) -> None:
    xml = f"""<mujoco><worldbody><body><joint name="j" axis="0 0 1"/>
      <geom size="0.1" pos="0.5 0 0"/><site name="s" pos="0.5 0 0"/></body></worldbody>
      <actuator>{actuator}</actuator></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    with pytest.raises(UnsupportedModelError) as err:
        CBFFilter(model, [Sphere((1.0, 0.0, 0.0), 0.1)], point="s")
    assert str(err.value) == message


def test_dh_dt_with_gravity_compensation_through_the_actuators(rng: np.random.Generator) -> None:
    # MuJoCo adds qfrc_gravcomp to qfrc_actuator on joints with actuatorgravcomp: c must keep it.
    xml = """<mujoco><option timestep="0.001" integrator="RK4" gravity="0 0 -9.81"/>
      <worldbody><body name="a" gravcomp="1"><joint name="j1" axis="0 1 0" actuatorgravcomp="true"/>
      <geom type="capsule" fromto="0 0 0 0.5 0 0" size="0.03" mass="1"/>
      <body name="b" pos="0.5 0 0" gravcomp="0.5"><joint name="j2" axis="0 1 0"/>
      <geom type="capsule" fromto="0 0 0 0.4 0 0" size="0.03" mass="0.7"/>
      <site name="tip" pos="0.4 0 0"/></body></body></worldbody>
      <actuator><motor joint="j1" gear="10"/><motor joint="j2" gear="5"/></actuator></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    cbf = CBFFilter(model, [Sphere((0.5, 0.0, -0.5), 0.1)], point="tip")
    assert cbf.dynamics.actuators.has_bias
    assert _check_derivative(model, cbf, rng) < 1e-6
