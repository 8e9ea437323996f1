"""Shared fixtures: the paper's arm, a 3-link chain with damping and gravity, random states."""

# ruff: noqa: I001  (mjcbf.viz.gl first: it chooses MUJOCO_GL before mujoco loads)
from __future__ import annotations

import warnings
from typing import Any
from collections.abc import Callable

import mjcbf.viz.gl  # noqa: F401  (headless GL for the test process: egl, else osmesa)
import mujoco
import numpy as np
import pytest

from mjcbf.envs.model import ArmParameters, build_model

# A 3-link spatial chain: joint damping, armature, gravity, motor + position actuators, a site.
CHAIN_XML = """
<mujoco model="chain3">
  <option timestep="0.001" integrator="RK4" gravity="0 0 -9.81"><flag contact="disable"/></option>
  <default><joint damping="0.3" armature="0.01"/><geom contype="0" conaffinity="0"/></default>
  <worldbody>
    <body name="a" pos="0 0 0.5">
      <joint name="j1" type="hinge" axis="0 0 1"/>
      <geom name="ga" type="capsule" fromto="0 0 0 0.4 0 0" size="0.03" mass="1.2"/>
      <body name="b" pos="0.4 0 0">
        <joint name="j2" type="hinge" axis="0 1 0"/>
        <geom name="gb" type="capsule" fromto="0 0 0 0.35 0 0" size="0.03" mass="0.8"/>
        <body name="c" pos="0.35 0 0">
          <joint name="j3" type="hinge" axis="0 1 0"/>
          <geom name="gc" type="capsule" fromto="0 0 0 0.3 0 0" size="0.03" mass="0.5"/>
          <site name="tip" pos="0.3 0 0"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="m1" joint="j1" gear="20"/>
    <motor name="m2" joint="j2" gear="30"/>
    <position name="p3" joint="j3" kp="15" kv="1"/>
  </actuator>
</mujoco>
"""


@pytest.fixture
def arm_model() -> mujoco.MjModel:
    return build_model(ArmParameters())


@pytest.fixture(params=[0.0, 9.81], ids=["g0", "g9.81"])
def arm_params(request: pytest.FixtureRequest) -> ArmParameters:
    return ArmParameters(gravity=request.param)


@pytest.fixture
def chain_model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(CHAIN_XML)


@pytest.fixture
def closed_loop() -> Callable[..., tuple[float, int]]:
    """``closed_loop(cbf, data, nominal, monitor, steps, n_sub, feasible=True, check=None)``:
    ``steps`` control periods of ``u = cbf.filter(data, nominal(k))`` held for ``n_sub`` physics
    steps, u finite (and feasible) at every call, ``check(result)`` if given; returns (min over
    every physics step of the monitor's V, the number of calls where the filter acted)."""

    def run(
        cbf: Any,
        data: mujoco.MjData,
        nominal: Callable[[int], np.ndarray],
        monitor: Any,
        steps: int,
        n_sub: int,
        feasible: bool = True,
        check: Callable[[Any], None] | None = None,
    ) -> tuple[float, int]:
        model, min_V, active = cbf.model, np.inf, 0
        for k in range(steps):
            mujoco.mj_forward(model, data)
            result = cbf.filter(data, nominal(k))
            assert np.all(np.isfinite(result.u))
            assert result.feasible or not feasible
            if check is not None:
                check(result)
            active += result.active
            data.ctrl[:] = result.u
            for _ in range(n_sub):
                mujoco.mj_step(model, data)
                min_V = min(min_V, monitor.distance(data))
        return min_V, active

    return run


@pytest.fixture
def warnings_of() -> Callable[..., list[str]]:
    """``warnings_of(check, *args)``: the messages of every warning ``check(*args)`` gives."""

    def run(check: Callable[..., object], *args: object, **kwargs: object) -> list[str]:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check(*args, **kwargs)
        return [str(w.message) for w in caught]

    return run


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
