"""Build the point-mass 2-link arm (Sec. 4.1) as a MuJoCo model, with every parameter set here.

The asset ``assets/two_link_arm.xml`` holds the defaults of Sec. 5.1; :func:`build_model` edits it
through :class:`mujoco.MjSpec` so that one XML file serves every parameter set.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from importlib import resources

import mujoco
import numpy as np

from mjcbf.errors import InvalidParameterError, UnknownNameError
from mjcbf.validate import positive

_ASSET = "two_link_arm.xml"
_POINT_INERTIA = 1e-9  # [kg m^2] tiny rotational inertia of the point masses (<= 1e-8, see design)
INTEGRATORS: dict[str, int] = {
    "euler": int(mujoco.mjtIntegrator.mjINT_EULER),
    "rk4": int(mujoco.mjtIntegrator.mjINT_RK4),
    "implicit": int(mujoco.mjtIntegrator.mjINT_IMPLICIT),
    "implicitfast": int(mujoco.mjtIntegrator.mjINT_IMPLICITFAST),
}
MOTOR_NAMES = ("shoulder_motor", "elbow_motor")


def asset_xml() -> str:
    """The MJCF text of the 2-link arm, read as package data (never relative to the CWD)."""
    return resources.files("mjcbf.assets").joinpath(_ASSET).read_text(encoding="utf-8")


@dataclass(frozen=True)
class ArmParameters:
    """Physical and numerical parameters of the arm; defaults are those of Sec. 5.1.

    Attributes:
        m1: Point mass M1 at the elbow [kg].
        m2: Point mass M2 at the tip [kg].
        l1: Length L1 of link 1 [m].
        l2: Length L2 of link 2 [m].
        gravity: Gravitational acceleration along -y of the arm's plane [m/s^2]; 0 = horizontal.
        timestep: Physics step [s].
        integrator: One of ``INTEGRATORS`` ("rk4" by default).
        obstacle_center: Centre y_o of the drawn obstacle, shape (2,) [m].
        obstacle_radius: Radius δ_o of the drawn obstacle [m].
        gear: Torque scale: joint torque [N m] = gear x ctrl, ctrl in [-1, 1].
        ctrl_limited: Whether MuJoCo clamps ctrl to [-1, 1] (the default, as the asset says);
            False gives the paper's unbounded torques, for a filter with ``ctrl_bounds=None``.
    """

    m1: float = 1.0
    m2: float = 1.0
    l1: float = 1.0
    l2: float = 1.0
    gravity: float = 0.0
    timestep: float = 0.001
    integrator: str = "rk4"
    obstacle_center: tuple[float, float] = (0.0, -2.0)
    obstacle_radius: float = 0.2
    gear: float = 100.0
    ctrl_limited: bool = True

    def __post_init__(self) -> None:
        positive("m1", self.m1, "[kg]")
        positive("m2", self.m2, "[kg]")
        positive("l1", self.l1, "[m]")
        positive("l2", self.l2, "[m]")
        positive("timestep", self.timestep, "[s]")
        positive("obstacle_radius", self.obstacle_radius, "[m]")
        positive("gear", self.gear, "[N m per unit ctrl]")
        if not isinstance(self.ctrl_limited, bool):
            raise InvalidParameterError(
                f"ctrl_limited must be True or False, got {self.ctrl_limited!r}"
            )
        if not math.isfinite(float(self.gravity)) or self.gravity < 0.0:
            raise InvalidParameterError(
                f"gravity must be a finite number >= 0 [m/s^2] (it acts along -y), "
                f"got {self.gravity!r}"
            )
        if self.integrator not in INTEGRATORS:
            raise UnknownNameError(
                f"unknown integrator {self.integrator!r}; valid integrators: "
                f"{', '.join(sorted(INTEGRATORS))}"
            )
        center = np.asarray(self.obstacle_center, dtype=np.float64)
        if center.shape != (2,) or not np.all(np.isfinite(center)):
            raise InvalidParameterError(
                f"obstacle_center must be 2 finite numbers [m], got {self.obstacle_center!r}"
            )
        object.__setattr__(self, "obstacle_center", (float(center[0]), float(center[1])))


def build_model(params: ArmParameters | None = None) -> mujoco.MjModel:
    """Compile the arm for ``params`` (Sec. 4.1 geometry, Sec. 5.1 defaults)."""
    p = params if params is not None else ArmParameters()
    spec = mujoco.MjSpec.from_string(asset_xml())
    spec.option.timestep = p.timestep
    spec.option.integrator = INTEGRATORS[p.integrator]
    spec.option.gravity = [0.0, -p.gravity, 0.0]
    link2 = spec.body("link2")
    link2.pos = [p.l1, 0.0, 0.0]
    for body_name, mass, length in (("link1", p.m1, p.l1), ("link2", p.m2, p.l2)):
        body = spec.body(body_name)
        body.mass = mass
        body.ipos = [length, 0.0, 0.0]
        body.inertia = [_POINT_INERTIA] * 3
        body.explicitinertial = True
    spec.geom("link1_geom").fromto = [0, 0, 0, p.l1, 0, 0]
    spec.geom("link2_geom").fromto = [0, 0, 0, p.l2, 0, 0]
    spec.geom("elbow_marker").pos = [p.l1, 0, 0]
    spec.geom("tip_marker").pos = [p.l2, 0, 0]
    spec.site("end_effector").pos = [p.l2, 0, 0]
    spec.geom("reference_link1_geom").fromto = [0, 0, 0, p.l1, 0, 0]
    spec.geom("reference_link2_geom").fromto = [0, 0, 0, p.l2, 0, 0]
    spec.geom("reference_tip_geom").pos = [p.l2, 0, 0]
    obstacle = spec.body("obstacle")
    obstacle.pos = [p.obstacle_center[0], p.obstacle_center[1], 0.0]
    spec.geom("obstacle_geom").size = [p.obstacle_radius, 0.0, 0.0]
    for name in MOTOR_NAMES:
        spec.actuator(name).gear[0] = p.gear
        if not p.ctrl_limited:
            spec.actuator(name).ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE
    reach = p.l1 + p.l2
    spec.geom("grid_floor").size = [1.5 * reach, 1.5 * reach, 0.1]
    spec.camera("overview").pos = [0.0, 0.0, 1.55 * reach / math.tan(math.radians(22.5))]
    return spec.compile()
