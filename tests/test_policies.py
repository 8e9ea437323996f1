"""The pushing policies of the benchmarks: servo targets as ctrl, any gear."""

from __future__ import annotations

from types import SimpleNamespace

import mujoco
import pytest

from mjcbf.policies import servo_ctrl, towards_obstacle

ARM = """
<mujoco>
  <option timestep="0.002" gravity="0 0 0"/>
  <worldbody>
    <body name="link">
      <joint name="hinge" type="hinge" axis="0 0 1" damping="1"/>
      <geom name="rod" type="capsule" fromto="0 0 0 0.5 0 0" size="0.02" mass="1"/>
    </body>
    <geom name="obstacle" type="sphere" pos="0.4 0.3 0" size="0.05" contype="0" conaffinity="0"/>
  </worldbody>
  <actuator>
    <position joint="hinge" kp="20" kv="2" gear="{gear}" ctrlrange="-3 3"/>
  </actuator>
</mujoco>
"""


@pytest.mark.parametrize("gear", [1.0, 2.0, -1.0])
def test_servo_ctrl_holds_the_joint_at_the_target_for_any_gear(gear: float) -> None:
    model = mujoco.MjModel.from_xml_string(ARM.format(gear=gear))
    data = mujoco.MjData(model)
    data.ctrl[0] = servo_ctrl(model, 0, 0.4)
    for _ in range(5000):
        mujoco.mj_step(model, data)
    assert data.qpos[0] == pytest.approx(0.4, abs=1e-6)


@pytest.mark.parametrize("gear", [1.0, 2.0, -1.0])
def test_towards_obstacle_pushes_the_link_at_the_obstacle_for_any_gear(gear: float) -> None:
    model = mujoco.MjModel.from_xml_string(ARM.format(gear=gear))
    data = mujoco.MjData(model)
    env = SimpleNamespace(model=model, data=data, action_space=None, frame_skip=1)
    env.action_space = SimpleNamespace(
        low=model.actuator_ctrlrange[:, 0], high=model.actuator_ctrlrange[:, 1]
    )
    obstacle, rod = model.geom("obstacle").id, model.geom("rod").id
    mujoco.mj_forward(model, data)
    policy = towards_obstacle(env, obstacle, (rod,), None)
    start = mujoco.mj_geomDistance(model, data, rod, obstacle, 10.0, None)
    for k in range(500):
        mujoco.mj_forward(model, data)
        data.ctrl[:] = policy(k, data)
        mujoco.mj_step(model, data)
    end = mujoco.mj_geomDistance(model, data, rod, obstacle, 10.0, None)
    assert start > 0.2 and end < 0.01  # pushed onto its surface, whatever the gear's sign
