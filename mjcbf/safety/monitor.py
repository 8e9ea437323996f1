"""Ground truth for safety claims: V recomputed from the state, never taken from the filter.

The monitor measures every pair there is, with no cutoff and no dropping of rows: it does not
share the filter's ``Clearance``. It does share the name resolution and the self-collision pair
filter of ``mjcbf.safety.geometry``, MuJoCo's distance query ``mj_geomDistance`` and, for a single
point against a geom, ``mjcbf.safety.shapes``.
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np

from mjcbf.errors import InvalidParameterError
from mjcbf.safety import kernels
from mjcbf.safety.barriers import HalfSpace, Obstacle, Sphere, check_obstacles, pack_obstacles
from mjcbf.safety.dynamics import resolve_point
from mjcbf.safety.geometry import (
    Geom,
    Robot,
    geom_id,
    resolve_robot,
    self_collision_pairs,
)
from mjcbf.validate import require

_FAR = 1e6  # [m] distmax of the ground truth: every pair is measured, however far


class SafetyMonitor:
    """min over every robot–obstacle pair of V, with the poses recomputed from ``qpos`` by
    ``mj_kinematics`` (and, with ``self_collision``, over the robot's own pairs that MuJoCo would
    collide; with ``joint_limits``, the distances of the joints to their limits).

    ``mj_kinematics`` only overwrites position-dependent quantities that the next ``mj_step``
    recomputes anyway, so measuring between physics steps does not change the simulation.

    Args:
        model: The MuJoCo model.
        obstacles: Sphere/HalfSpace/Geom keep-out regions.
        point: Site or body (default "end_effector" unless ``robot`` is given).
        robot: The robot's geoms (``mjcbf.Subtree`` or geom names) instead of a point.
        self_collision: Also measure the robot's own pairs.
        joint_limits: Also measure q − q_lo and q_hi − q of limited hinge and slide joints.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        obstacles: Sequence[Obstacle] | Obstacle,
        point: str | None = None,
        *,
        robot: Robot | None = None,
        self_collision: bool = False,
        joint_limits: bool = False,
    ) -> None:
        require("model", model, mujoco.MjModel, "a mujoco.MjModel")
        self.model = model
        self.obstacles = check_obstacles(obstacles)  # type: ignore[arg-type]
        self.python = [o for o in self.obstacles if isinstance(o, (Sphere, HalfSpace))]
        self._packed = pack_obstacles(self.python)
        self.geoms = [
            geom_id(model, o.name, "obstacle") for o in self.obstacles if isinstance(o, Geom)
        ]
        self.robot = None if robot is None else resolve_robot(model, robot)
        if self.robot is None:
            self.kind, self.id = resolve_point(model, "end_effector" if point is None else point)
            self.pairs: tuple[tuple[int, int], ...] = ()
        else:
            if point is not None:
                raise InvalidParameterError("give point= or robot=, not both")
            self.kind, self.id = "geoms", -1
            self.pairs = tuple((r, o) for r in self.robot for o in self.geoms)
            if self_collision:
                self.pairs += self_collision_pairs(model, self.robot)
        # the geoms whose poses a distance reads (a NaN pose elsewhere does not matter)
        self._measured = np.array(sorted(set(self.geoms) | set(self.robot or ())), dtype=np.int64)
        self.joint_limits = bool(joint_limits)
        hinge_slide = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
        self._limited = [
            j
            for j in range(model.njnt)
            if model.jnt_limited[j] and model.jnt_type[j] in hinge_slide
        ]
        self._n, self._w = np.zeros(3), np.zeros(3)

    def distance(self, data: mujoco.MjData) -> float:
        """min V [m] at the current qpos (negative: inside an obstacle, or in collision)."""
        m = self.model
        mujoco.mj_kinematics(m, data)
        used = self._measured
        if used.size and not (
            np.isfinite(data.geom_xpos[used]).all() and np.isfinite(data.geom_xmat[used]).all()
        ):
            return -np.inf  # a NaN pose of a measured geom: no distance can be measured
        worst = np.inf
        if self.robot is None:
            p = np.asarray(data.site_xpos[self.id] if self.kind == "site" else data.xpos[self.id])
            if self.python:  # a NaN p gives NaN: unmeasurable, caught at the end
                worst = _least(worst, float(kernels.min_distance(p, *self._packed)))
            if self.geoms:
                if not np.isfinite(p).all():
                    return -np.inf
                from mjcbf.safety.shapes import point_geom_distance

                for g in self.geoms:
                    worst = _least(worst, point_geom_distance(m, data, g, p, self._n, self._w))
        else:
            for a, b in self.pairs:
                worst = _least(worst, mujoco.mj_geomDistance(m, data, a, b, _FAR, None))
            if self.python:
                from mjcbf.safety.shapes import point_geom_distance

                for g in self.robot:
                    for s in self.python:
                        assert isinstance(s, Sphere)
                        centre = np.asarray(s.center, dtype=np.float64)
                        d = point_geom_distance(m, data, g, centre, self._n, self._w)
                        worst = _least(worst, d - s.radius)
        if self.joint_limits:
            for j in self._limited:
                q = float(data.qpos[m.jnt_qposadr[j]])
                lo, hi = m.jnt_range[j]
                worst = _least(worst, _least(q - lo, hi - q))
        return float(worst) if worst == worst else -np.inf  # NaN: unmeasurable, not safe


def _least(a: float, b: float) -> float:
    """min(a, b), NaN when either is NaN (Python's min keeps its first argument against a NaN)."""
    return a if a != a or a <= b else b
