"""``SafeActionWrapper``: the CBF filter as a Gymnasium action wrapper for any MuJoCo env."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, SupportsFloat

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from mjcbf.errors import InvalidActionError, UnsupportedModelError
from mjcbf.safety.barriers import Obstacle
from mjcbf.safety.bounds import Bounds, action_bounds
from mjcbf.safety.filter import Alpha, CBFFilter, FilterResult
from mjcbf.safety.geometry import Robot
from mjcbf.safety.monitor import SafetyMonitor
from mjcbf.safety.shield import Certificate

Array = NDArray[np.float64]


class SafeActionWrapper(gym.ActionWrapper[Any, Any, Any]):
    """Filter every action through :class:`CBFFilter` before the wrapped MuJoCo env applies it.

    The env's action must be its ``data.ctrl`` (as in Gymnasium's MuJoCo envs and ours). Each
    ``step``: check the action (shape, finite) before anything is simulated, clip it to the
    action space, ``mj_forward`` the current state, filter, step. ``info["cbf"]`` holds ``h``,
    ``V`` (min over the barriers), ``active``, ``correction``, ``feasible``, ``status``,
    ``slack``, ``nearest``, ``witness`` (its segment: robot point, obstacle point, shape (6,), at
    the state after the step), ``nominal_action``; with the braking shield, ``info["shield"]`` holds
    its ``weight`` λ and whether the applied u is ``certified``; ``info["cost"]`` is 1.0 if V < 0
    after any physics step of this env step (V recomputed from qpos, Safety-Gymnasium's
    convention), else 0.0, or the env's own cost if that is larger (it never hides a violation
    the env reports; the env's own stays in ``info["env_cost"]``).

    Args:
        env: A Gymnasium env whose ``unwrapped`` has MuJoCo ``model`` and ``data``, Box actions.
        obstacles: Sphere/HalfSpace/Geom keep-out regions.
        point, time_headway, alpha, ctrl_bounds, solver: as for :class:`CBFFilter`.
        robot, self_collision, joint_limits: as for :class:`CBFFilter` (the whole body).
        discretization: "sampled" (default: the condition on MuJoCo's prediction of the next
            control period, the env's ``frame_skip`` physics steps) or "continuous" (the paper's
            condition at the sample only, which lets h̃ drift between samples).
        shield: "auto" (default: the braking shield whenever the ctrl is bounded, so that the
            filter stays feasible under the ctrl range; see ``mjcbf.safety.shield``), "on" or
            "off"; as for :class:`CBFFilter`. It reports in ``info["shield"]``.
    """

    def __init__(
        self,
        env: gym.Env[Any, Any],
        obstacles: Sequence[Obstacle] | Obstacle,
        point: str | None = None,
        time_headway: float = 1.8,
        alpha: Alpha = 1.0,
        ctrl_bounds: Bounds = "auto",
        solver: str = "auto",
        discretization: str = "sampled",
        shield: str = "auto",
        *,
        robot: Robot | None = None,
        self_collision: bool = False,
        joint_limits: bool = False,
    ) -> None:
        if not isinstance(env.action_space, spaces.Box):
            raise TypeError(
                "SafeActionWrapper needs a Box action space (continuous ctrl), got "
                f"{type(env.action_space).__name__}: {env.action_space}"
            )
        base = env.unwrapped
        model, data = getattr(base, "model", None), getattr(base, "data", None)
        if not isinstance(model, mujoco.MjModel) or not isinstance(data, mujoco.MjData):
            raise TypeError(
                "SafeActionWrapper needs a MuJoCo env (env.unwrapped.model: mujoco.MjModel, "
                f"env.unwrapped.data: mujoco.MjData), got {type(base).__name__} with model of "
                f"type {type(model).__name__} and data of type {type(data).__name__}"
            )
        if env.action_space.shape != (model.nu,):
            raise UnsupportedModelError(
                f"the action must be the model's ctrl: action space shape {env.action_space.shape} "
                f"!= ({model.nu},) actuators"
            )
        super().__init__(env)
        self.model, self.data = model, data
        if isinstance(ctrl_bounds, str) and ctrl_bounds == "auto":
            ctrl_bounds = action_bounds(model, env.action_space.low, env.action_space.high)
        self.cbf = CBFFilter(
            model,
            obstacles,
            point=point,
            time_headway=time_headway,
            alpha=alpha,
            ctrl_bounds=ctrl_bounds,
            solver=solver,
            discretization=discretization,
            period_steps=int(getattr(base, "frame_skip", 1)),
            shield=shield,
            robot=robot,
            self_collision=self_collision,
            joint_limits=joint_limits,
        )
        self.monitor = SafetyMonitor(
            model,
            self.cbf.obstacles,
            point,
            robot=robot,
            self_collision=self_collision,
            joint_limits=joint_limits,
        )
        self.last_result: FilterResult | None = None
        self._step_min_V = np.inf
        self._watching = False  # True once V is measured after every physics step
        self._watch_physics_steps(base)

    def _watch_physics_steps(self, base: Any) -> None:
        """Measure V after every physics step of Gymnasium's ``MujocoEnv`` (frame skip > 1)."""
        if getattr(base, "_step_mujoco_simulation", None) is None:
            return
        base._step_mujoco_simulation = _PhysicsStepWatcher(self, base)
        self._watching = True

    def record_V(self) -> None:
        """Fold V of the current physics state into this env step's worst V (the watcher's
        hook, after every physics step)."""
        self._step_min_V = min(self._step_min_V, self.monitor.distance(self.data))

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        """Reset the env and the filter's memory of its previous answer."""
        self.cbf.reset()
        self.last_result = None
        return self.env.reset(**kwargs)

    def certify(self) -> Certificate:
        """Whether the env's current state is in the filter's certified set (its braking
        rollout reaches rest safely, ``mjcbf.safety.shield``); nothing is changed."""
        mujoco.mj_forward(self.model, self.data)
        return self.cbf.certify(self.data)

    def check_action(self, action: Any) -> Array:
        """The action as float64 of the right shape and finite, else ``InvalidActionError``."""
        try:
            arr = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError) as err:
            raise InvalidActionError(f"action must be numeric, got {action!r}") from err
        shape = self.action_space.shape
        if arr.shape != shape:
            raise InvalidActionError(f"action must have shape {shape}, got shape {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise InvalidActionError(f"action must be finite (no NaN or inf), got {arr.tolist()}")
        return arr

    def action(self, action: Any) -> Array:
        """Filter ``action`` at the env's current state (clipped to the action space first)."""
        return self.filter_action(action)

    def filter_action(self, action: Any) -> Array:
        """Check ``action``, clip it to the action space, bring ``data`` up to date and filter it
        at the current state; the result is kept as ``last_result``. Nothing is simulated."""
        nominal = self.check_action(action)
        space = self.action_space
        assert isinstance(space, spaces.Box)
        mujoco.mj_forward(self.model, self.data)
        self.last_result = self.cbf.filter(self.data, np.clip(nominal, space.low, space.high))
        return self.last_result.u

    def start_step(self) -> None:
        """Start measuring V for the env step about to be simulated (before ``env.step``)."""
        self._step_min_V = np.inf

    def step_info(
        self, nominal_action: Array, env_info: dict[str, Any] | None = None
    ) -> dict[str, Any]:
        """``{"cbf": ..., "cost": ...}`` of the env step just simulated (after ``env.step``).

        ``info["cost"]`` never hides a violation: it is the maximum of the wrapper's own
        measurement and the env's own ``cost`` in ``env_info`` (the env's info of this step),
        which stays under ``info["env_cost"]``."""
        if not self._watching:
            self._step_min_V = self.monitor.distance(self.data)
        result = self.last_result
        if result is None:
            raise RuntimeError("step_info() needs filter_action() first")
        cbf = {
            "h": result.h,
            "V": result.V,
            "active": result.active,
            "correction": result.correction,
            "feasible": result.feasible,
            "status": result.status,
            "slack": result.slack,
            "nearest": result.nearest,
            "witness": self.cbf.nearest_segment(self.data),
            "nominal_action": nominal_action,
        }
        cost = 1.0 if self._step_min_V < 0.0 else 0.0
        info: dict[str, Any] = {"cbf": cbf, "cost": cost}
        if env_info is not None and "cost" in env_info:
            env_cost = float(env_info["cost"])
            info["env_cost"] = env_cost
            info["cost"] = max(cost, env_cost)
        if self.cbf.shield is not None:  # the shield's own report
            shield = result.shield
            info["shield"] = {
                "weight": 0.0 if shield is None else shield.weight,
                "certified": shield is not None and shield.certified,
            }
        return info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        nominal = self.check_action(action)
        self.start_step()
        obs, reward, terminated, truncated, info = self.env.step(self.filter_action(nominal))
        return obs, reward, terminated, truncated, {**info, **self.step_info(nominal, info)}


class _PhysicsStepWatcher:
    """Stands in for ``MujocoEnv._step_mujoco_simulation``: the physics steps one at a time, V
    measured after each. A class rather than a closure so that the wrapped env pickles."""

    def __init__(self, wrapper: SafeActionWrapper, base: Any) -> None:
        self.wrapper, self.base = wrapper, base
        # another watcher already installed on this env (a second wrapper) stays in the chain
        self.inner: Callable[[Any, int], None] | None = base.__dict__.get("_step_mujoco_simulation")

    def __call__(self, ctrl: Any, n_frames: int) -> None:
        for _ in range(n_frames):
            if self.inner is not None:
                self.inner(ctrl, 1)
            else:
                type(self.base)._step_mujoco_simulation(self.base, ctrl, 1)
            self.wrapper.record_V()
