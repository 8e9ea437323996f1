"""Force-limited actuators: forcerange as a state-dependent ctrl box, actuatorfrcrange as rows."""

from __future__ import annotations

from collections.abc import Callable

import mujoco
import numpy as np
import pytest

from mjcbf import CBFFilter, Geom, Sphere, Subtree
from mjcbf.safety.bounds import CtrlBox
from mjcbf.safety.dynamics import AffineDynamics

# Position servos with kp, kv and forcerange (as real arms ship), a motor on a joint whose total
# actuator force is limited (actuatorfrcrange), gravity, a box obstacle on a mocap body.
_XML = """
<mujoco>
  <compiler angle="radian"/>
  <option timestep="0.002" integrator="Euler" gravity="0 0 -9.81"><flag contact="disable"/></option>
  <worldbody>
    <body name="link1" pos="0 0 0.5">
      <joint name="j1" axis="0 0 1" range="-2 2" damping="0.5" armature="0.05"/>
      <geom name="g1" type="capsule" fromto="0 0 0 0.3 0 0" size="0.04"/>
      <body name="link2" pos="0.3 0 0">
        <joint name="j2" axis="0 1 0" range="-2 2" damping="0.5" armature="0.05"
               actuatorfrcrange="-6 6"/>
        <geom name="g2" type="capsule" fromto="0 0 0 0.3 0 0" size="0.035"/>
        <site name="tip" pos="0.3 0 0"/>
      </body>
    </body>
    <body name="box_body" mocap="true" pos="0.45 0.25 0.5">
      <geom name="box" type="box" size="0.05 0.05 0.05" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
  <actuator>
    <position name="p1" joint="j1" kp="50" kv="5" ctrlrange="-2 2" forcerange="-8 8"/>
    <position name="p2" joint="j2" kp="40" kv="4" ctrlrange="-2 2" forcerange="-10 10"/>
    <motor name="m2" joint="j2" gear="1" ctrlrange="-3 3"/>
  </actuator>
</mujoco>
"""
MODEL = mujoco.MjModel.from_xml_string(_XML)


def _data(q: tuple[float, float], qd: tuple[float, float]) -> mujoco.MjData:
    data = mujoco.MjData(MODEL)
    data.qpos[:], data.qvel[:] = q, qd
    mujoco.mj_forward(MODEL, data)
    return data


def test_the_box_ends_are_where_mujoco_starts_to_clamp() -> None:
    dyn = AffineDynamics(MODEL)
    box = CtrlBox(
        MODEL, dyn.actuators, (MODEL.actuator_ctrlrange[:, 0], MODEL.actuator_ctrlrange[:, 1])
    )
    data = _data((0.3, -0.4), (0.5, -1.0))
    lo, hi = box.at(data)
    for i, name in ((0, "p1"), (1, "p2")):
        f_lo, f_hi = MODEL.actuator(name).forcerange
        for u, force in ((lo[i], f_lo), (hi[i], f_hi)):
            if MODEL.actuator_ctrlrange[i, 0] < u < MODEL.actuator_ctrlrange[i, 1]:
                data.ctrl[:] = 0.0
                data.ctrl[i] = u
                mujoco.mj_forward(MODEL, data)
                assert data.actuator_force[i] == pytest.approx(force, abs=1e-9)
    assert box.moves and lo[2] == -3.0 and hi[2] == 3.0  # the motor keeps its ctrlrange


def test_inside_the_box_the_acceleration_is_affine_in_ctrl() -> None:
    """MuJoCo's qacc equals M⁻¹(B u + c) for every u in the box and meeting the coupling rows."""
    dyn = AffineDynamics(MODEL)
    box = CtrlBox(
        MODEL, dyn.actuators, (MODEL.actuator_ctrlrange[:, 0], MODEL.actuator_ctrlrange[:, 1])
    )
    rng = np.random.default_rng(0)
    checked = pinned = 0
    for _ in range(300):  # fast states too: an actuator's interval can miss its ctrlrange
        data = _data(tuple(rng.uniform(-1.9, 1.9, 2)), tuple(rng.uniform(-8, 8, 2)))
        lo, hi = box.at(data)
        u = rng.uniform(lo, hi)
        A, b = box.rows(data)
        if np.any(A @ u < b):
            continue
        stuck = box.pinned(data)
        pinned += stuck[0].size > 0
        sol = dyn.solve(data, stuck).copy()
        data.ctrl[:] = u
        mujoco.mj_forward(MODEL, data)
        np.testing.assert_allclose(data.qacc, sol[:-1].T @ u + sol[-1], rtol=1e-9, atol=1e-9)
        checked += 1
    assert checked > 50 and pinned > 5


def test_a_zero_gain_actuator_does_not_bound_ctrl() -> None:
    """A force-limited actuator whose force does not depend on ctrl (gain 0) leaves u free."""
    xml = """<mujoco><worldbody><body name="b"><joint name="j" axis="0 0 1"/>
      <geom name="g" size="0.1" pos="0.5 0 0"/></body></worldbody><actuator>
      <general joint="j" gainprm="0" biastype="affine" biasprm="0 -1 0" forcerange="-1 1"/>
      <motor joint="j"/></actuator></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    box = CtrlBox(model, AffineDynamics(model).actuators, None)
    data = mujoco.MjData(model)
    data.qpos[0] = 0.3
    mujoco.mj_forward(model, data)
    lo, hi = box.at(data)
    assert np.all(np.isneginf(lo)) and np.all(np.isposinf(hi))


def test_coupling_rows_are_the_joints_actuatorfrcrange() -> None:
    dyn = AffineDynamics(MODEL)
    box = CtrlBox(MODEL, dyn.actuators, None)
    data = _data((0.2, 0.1), (0.0, 0.5))
    A, b = box.rows(data)
    assert A.shape == (2, 3)
    # joint j2's total force: p2 + m2; the rows bound it within [-6, 6]
    u = np.array([0.0, -0.05, 0.0])  # p2 pushes -8 N m: the motor must give +2 (within ±3)
    u[2] = (b[0] - A[0, :2] @ u[:2]) / A[0, 2]  # on the lower row
    data.ctrl[:] = u
    mujoco.mj_forward(MODEL, data)
    assert data.qfrc_actuator[1] == pytest.approx(-6.0, abs=1e-9)


@pytest.mark.parametrize("discretization", ["continuous", "sampled"])
def test_the_filter_passes_a_safe_nominal_and_answers_inside_the_force_box(
    discretization: str,
) -> None:
    """A nominal whose own (clamped) forces are safe passes unchanged, even beyond the force box;
    otherwise the answer lies in the box and meets the coupling rows."""
    cbf = CBFFilter(
        MODEL,
        [Geom("box")],
        robot=Subtree("link1"),
        time_headway=0.3,
        alpha=5.0,
        discretization=discretization,
        period_steps=5,
        shield="off",
    )
    rng = np.random.default_rng(1)
    passed = answered = 0
    for _ in range(60):
        data = _data(tuple(rng.uniform(-1, 1, 2)), tuple(rng.uniform(-1, 1, 2)))
        if cbf.clearance.min_distance(data) < 0.02:
            continue
        u_hat = rng.uniform(-3, 3, 3)
        result = cbf.filter(data, u_hat)
        if result.solver == "nominal":  # û passed (clipped to the ctrlrange only)
            np.testing.assert_array_equal(result.u, np.clip(u_hat, *cbf.bounds))  # type: ignore[misc]
            passed += 1
            continue
        lo, hi = cbf.box.at(data)
        assert np.all(result.u >= lo - 1e-9) and np.all(result.u <= hi + 1e-9)
        A, b = cbf.box.rows(data)
        if result.feasible:
            assert np.all(A @ result.u >= b - 1e-6)
        answered += 1
    assert passed > 0 and answered > 0


def test_force_limited_arm_with_the_shield_stays_out_under_an_adversary(
    closed_loop: Callable[..., tuple[float, int]],
) -> None:
    """Position targets pushed through the box, the shield on (ctrl is bounded): V over every pair,
    recomputed after every physics step, stays ≥ 0 and the filter stays feasible."""
    from mjcbf.safety.monitor import SafetyMonitor

    cbf = CBFFilter(
        MODEL,
        [Geom("box"), Sphere((0.0, -0.45, 0.5), 0.06)],
        robot=Subtree("link1"),
        time_headway=0.2,
        alpha=10.0,
        discretization="sampled",
        period_steps=5,
    )
    assert cbf.shield is not None
    monitor = SafetyMonitor(MODEL, cbf.obstacles, robot=Subtree("link1"))
    data = _data((-0.6, 0.0), (0.0, 0.0))
    data.ctrl[:2] = data.qpos
    assert cbf.certify(data).certified
    targets = (np.array([0.9, 0.2, 3.0]), np.array([-1.8, 0.0, -3.0]))
    min_V, active = closed_loop(cbf, data, lambda k: targets[k >= 75], monitor, 150, 5)
    assert min_V >= 0.0 and active > 20


def test_rows_with_force_limited_actuators_match_finite_differences() -> None:
    """dh̃/dt = L u + a for u in the state's box (servos pinned at a force limit included)
    equals the central difference of h̃ along MuJoCo's own motion with that ctrl."""
    cbf = CBFFilter(MODEL, [Geom("box")], robot=Subtree("link1"), time_headway=0.3, shield="off")
    rng = np.random.default_rng(3)
    checked = pinned = 0
    for _ in range(80):
        data = _data(tuple(rng.uniform(-1.9, 1.9, 2)), tuple(rng.uniform(-8, 8, 2)))
        lo, hi = cbf.box.at(data)
        u = rng.uniform(lo, hi)
        A, b = cbf.box.rows(data)
        if np.any(A @ u < b):
            continue
        pinned += cbf.box.pinned(data)[0].size > 0
        rows = cbf.rows(data)
        data.ctrl[:] = u
        mujoco.mj_forward(MODEL, data)
        dt, fd = 1e-5, []
        for sign in (1.0, -1.0):
            moved = mujoco.MjData(MODEL)
            moved.qpos[:] = data.qpos
            mujoco.mj_integratePos(
                MODEL, moved.qpos, data.qvel + 0.5 * sign * dt * data.qacc, sign * dt
            )
            moved.qvel[:] = data.qvel + sign * dt * data.qacc
            moved.mocap_pos[:], moved.mocap_quat[:] = data.mocap_pos, data.mocap_quat
            mujoco.mj_kinematics(MODEL, moved)
            mujoco.mj_comPos(MODEL, moved)
            h, V = np.zeros(cbf.clearance.size), np.zeros(cbf.clearance.size)
            cbf.clearance.headways(moved, cbf.tau_d, h, V, True)
            fd.append(h)
        rate = (fd[0] - fd[1]) / (2 * dt)
        for k, row in enumerate(rows):
            assert float(row.L @ u + row.a) == pytest.approx(rate[k], rel=2e-4, abs=2e-4)
            checked += 1
    assert checked > 20 and pinned >= 2  # some states with a servo pinned at its force limit
