"""Ground truth for safety claims: V recomputed from the state, never taken from the filter."""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np

from mjcbf.safety.barriers import Obstacle, check_obstacles
from mjcbf.safety.dynamics import resolve_point


class SafetyMonitor:
    """min over obstacles of V(p(q)), with p recomputed from ``qpos`` by ``mj_kinematics``.

    ``mj_kinematics`` only overwrites position-dependent quantities that the next ``mj_step``
    recomputes anyway, so measuring between physics steps does not change the simulation.
    """

    def __init__(
        self, model: mujoco.MjModel, obstacles: Sequence[Obstacle] | Obstacle, point: str
    ) -> None:
        self.model = model
        self.obstacles = check_obstacles(obstacles)  # type: ignore[arg-type]
        self.kind, self.id = resolve_point(model, point)

    def distance(self, data: mujoco.MjData) -> float:
        """min_i V_i [m] at the current qpos (negative: inside an obstacle)."""
        mujoco.mj_kinematics(self.model, data)
        p = data.site_xpos[self.id] if self.kind == "site" else data.xpos[self.id]
        return min(obstacle.distance(np.asarray(p)) for obstacle in self.obstacles)
