"""The safety bookkeeping of mjcbf's envs: V after every physics step, ``info["cost"]``."""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


class PhysicsStepCost:
    """A mixin for ``MujocoEnv`` subclasses (listed before it): the physics steps one at a time,
    V recomputed from qpos after each (``surface_distance``), and the step's ``info``: the reward
    terms (``_reward_terms``), ``V`` after the step, ``cost`` (1.0 if V < 0 after any physics step
    of this env step, Safety-Gymnasium's convention) and ``violation_steps`` (how many)."""

    model: mujoco.MjModel
    data: mujoco.MjData
    frame_skip: int
    render_mode: str | None
    _violation_steps: int = 0

    def surface_distance(self) -> float:
        """V [m] from the current qpos (negative inside)."""
        raise NotImplementedError

    def _reward_terms(self) -> dict[str, float]:
        """The reward's terms after a step; the reward is their sum."""
        raise NotImplementedError

    def _get_obs(self) -> Array:
        raise NotImplementedError

    def _step_mujoco_simulation(self, ctrl: Array, n_frames: int) -> None:
        self.data.ctrl[:] = ctrl
        for _ in range(n_frames):
            mujoco.mj_step(self.model, self.data)
            if self.surface_distance() < 0.0:
                self._violation_steps += 1

    def step(self, action: Array) -> tuple[Array, float, bool, bool, dict[str, Any]]:
        self._violation_steps = 0
        self.do_simulation(action, self.frame_skip)  # type: ignore[attr-defined]
        terms = self._reward_terms()
        obs = self._get_obs()
        info = {
            **terms,
            "V": self.surface_distance(),
            "cost": float(self._violation_steps > 0),
            "violation_steps": self._violation_steps,
        }
        if self.render_mode == "human":
            self.render()
        return obs, sum(terms.values()), False, False, info

    def render(self) -> Any:
        """Gymnasium's render; ``rgb_array`` and ``depth_array`` first make sure MuJoCo can render
        headless (:func:`mjcbf.viz.gl.require_rendering`: a ``mujoco`` imported without
        ``MUJOCO_GL`` is switched to EGL or OSMesa, else ``RenderingUnavailableError`` names the
        fix)."""
        if self.render_mode in ("rgb_array", "depth_array"):
            from mjcbf.viz.gl import require_rendering

            require_rendering()
        return super().render()  # type: ignore[misc]  # MujocoEnv.render, after this mixin

    def _get_reset_info(self) -> dict[str, Any]:
        V = self.surface_distance()
        return {"V": V, "cost": float(V < 0.0)}
