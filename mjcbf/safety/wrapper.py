"""``SafeActionWrapper``: the CBF filter as a Gymnasium action wrapper for any MuJoCo env."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, SupportsFloat

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from mjcbf.errors import InvalidActionError, InvalidTypeError, UnsupportedModelError
from mjcbf.safety import kernels
from mjcbf.safety.barriers import Obstacle
from mjcbf.safety.bounds import Bounds, action_bounds
from mjcbf.safety.filter import (
    MAX_PERIOD_STEPS,
    PERIOD_STEPS_WHY,
    Alpha,
    CBFFilter,
    FilterResult,
)
from mjcbf.safety.geometry import Robot
from mjcbf.safety.monitor import SafetyMonitor
from mjcbf.safety.shield import Certificate
from mjcbf.validate import integer, require

Array = NDArray[np.float64]


class SafeActionWrapper(gym.ActionWrapper[Any, Any, Any], gym.utils.RecordConstructorArgs):
    """Filter every action through :class:`CBFFilter` before the wrapped MuJoCo env applies it.

    The env's action must be its ``data.ctrl`` (as in Gymnasium's MuJoCo envs and ours). Each
    ``step``: check the action (shape, finite) before anything is simulated, clip it to the
    action space, ``mj_forward`` the current state, filter, step. ``info["cbf"]`` holds ``h``,
    ``V`` (min over the barriers), ``active``, ``correction``, ``feasible``, ``status``,
    ``slack``, ``nearest``, ``witness`` (its segment: robot point, obstacle point, shape (6,), at
    the state after the step), ``constraint_force`` (``FilterResult.constraint_force``),
    ``nominal_action`` and ``action`` (the u applied, in the action's units); with the braking
    shield, ``info["shield"]`` holds
    its ``weight`` λ and whether the applied u is ``certified``; ``info["cost"]`` is 1.0 if V < 0
    after any physics step of this env step (V recomputed from qpos, Safety-Gymnasium's
    convention), else 0.0, or the env's own cost if that is larger (it never hides a violation
    the env reports; the env's own stays in ``info["env_cost"]``).

    As Gymnasium's wrappers do, it records its arguments (``RecordConstructorArgs``): the wrapped
    env's ``spec`` lists it in ``additional_wrappers`` with them, and ``gymnasium.make(env.spec)``
    builds the same wrapped env again (where the env came from ``gymnasium.make``).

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
        require("env", env, gym.Env, "a gymnasium.Env (a MuJoCo env with Box actions)")
        if not isinstance(env.action_space, spaces.Box):
            raise InvalidTypeError(
                "SafeActionWrapper needs a Box action space (continuous ctrl), got "
                f"{type(env.action_space).__name__}: {env.action_space}"
            )
        base = env.unwrapped
        model, data = getattr(base, "model", None), getattr(base, "data", None)
        if not isinstance(model, mujoco.MjModel) or not isinstance(data, mujoco.MjData):
            raise InvalidTypeError(
                "SafeActionWrapper needs a MuJoCo env (env.unwrapped.model: mujoco.MjModel, "
                f"env.unwrapped.data: mujoco.MjData), got {type(base).__name__} with model of "
                f"type {type(model).__name__} and data of type {type(data).__name__}"
            )
        if env.action_space.shape != (model.nu,):
            raise UnsupportedModelError(
                f"the action must be the model's ctrl: action space shape {env.action_space.shape} "
                f"!= ({model.nu},) actuators"
            )
        period_steps = integer(
            "the env's frame_skip (the filter's period_steps)",
            getattr(base, "frame_skip", 1),
            1,
            MAX_PERIOD_STEPS,
            PERIOD_STEPS_WHY,
        )
        gym.ActionWrapper.__init__(self, env)
        arguments: dict[str, Any] = {
            "obstacles": obstacles,
            "point": point,
            "time_headway": time_headway,
            "alpha": alpha,
            "ctrl_bounds": ctrl_bounds,
            "solver": solver,
            "discretization": discretization,
            "shield": shield,
            "robot": robot,
            "self_collision": self_collision,
            "joint_limits": joint_limits,
        }
        # what the filter and the monitor are built from, kept to rebuild them for a rebuilt env
        self._filter_args: dict[str, Any] = {**arguments, "period_steps": period_steps}
        self._build(base)
        # checked: recorded (deep-copied) for the spec, which gymnasium.make builds it again from
        gym.utils.RecordConstructorArgs.__init__(self, **arguments)

    def _build(self, base: Any) -> None:
        """The filter, the monitor and the physics-step watcher for the env's model and data."""
        args = dict(self._filter_args)
        model, data = base.model, base.data
        self.model, self.data = model, data
        space = self.env.action_space
        assert isinstance(space, spaces.Box)
        # the action space, read once (a Wrapper's action_space walks the chain at every use)
        self._shape: tuple[int, ...] = space.shape
        self._low = np.asarray(space.low, dtype=np.float64)
        self._high = np.asarray(space.high, dtype=np.float64)
        if isinstance(args["ctrl_bounds"], str) and args["ctrl_bounds"] == "auto":
            args["ctrl_bounds"] = action_bounds(model, space.low, space.high)
        self.cbf = CBFFilter(model, **args)
        self.monitor = SafetyMonitor(
            model,
            self.cbf.obstacles,
            args["point"],
            robot=args["robot"],
            self_collision=args["self_collision"],
            joint_limits=args["joint_limits"],
        )
        self.last_result: FilterResult | None = None
        # V after every physics step: shared by the watcher and every (shallow) copy of this
        # wrapper, so that a copy reads what the env's physics steps measured
        self.steps = StepRecorder(self.monitor, data)
        self._watch_physics_steps(base)

    def __setstate__(self, state: dict[str, Any]) -> None:
        """After unpickling or a deep copy: follow the env's own model and data.

        Gymnasium's MuJoCo envs pickle as their constructor arguments (``EzPickle``) and are
        rebuilt, with a model and data of their own: the filter, the monitor and the watcher are
        then built again for them (the filter's memory of its last answer starts afresh, as the
        rebuilt env does). An env pickled as it is keeps its model, but MuJoCo pickles ``MjData``
        with a snapshot of its model, which the env never steps: the filter is told that this
        data is the env's."""
        self.__dict__.update(state)
        base: Any = self.env.unwrapped
        if base.model is not self.cbf.model or base.data is not self.data:
            self._build(base)
        self.cbf.adopt(base.data)

    def _watch_physics_steps(self, base: Any) -> None:
        """Measure V after every physics step of Gymnasium's ``MujocoEnv``; an env that steps
        its physics otherwise is accepted only if it steps once per env step (checked at every
        step), since then V after the step is V after its only physics step."""
        if getattr(base, "_step_mujoco_simulation", None) is None:
            frame_skip = getattr(base, "frame_skip", 1)
            if frame_skip != 1:
                raise UnsupportedModelError(
                    f"{type(base).__name__} has frame_skip={frame_skip!r} but is not a Gymnasium "
                    "MujocoEnv, so the wrapper cannot measure V after each of its physics steps "
                    "(a violation between them would go uncounted); derive the env from "
                    "gymnasium.envs.mujoco.MujocoEnv (its _step_mujoco_simulation is watched) or "
                    "step one physics step per env step"
                )
            return
        base._step_mujoco_simulation = _PhysicsStepWatcher(self.steps, base)
        self.steps.watched = True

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
        shape = self._shape
        if arr.shape != shape:
            raise InvalidActionError(f"action must have shape {shape}, got shape {arr.shape}")
        if not kernels.finite(arr):
            raise InvalidActionError(f"action must be finite (no NaN or inf), got {arr.tolist()}")
        return arr

    def action(self, action: Any) -> Array:
        """Filter ``action`` at the env's current state (clipped to the action space first)."""
        return self.filter_action(action)

    def filter_action(self, action: Any) -> Array:
        """Check ``action``, clip it to the action space, bring ``data`` up to date and filter it
        at the current state; the result is kept as ``last_result``. Nothing is simulated."""
        return self._filter_checked(self.check_action(action))

    def _filter_checked(self, nominal: Array) -> Array:
        """``filter_action`` of an action already checked (``check_action``)."""
        mujoco.mj_forward(self.model, self.data)
        clipped = kernels.clipped(nominal, self._low, self._high)  # np.clip's answer, faster
        self.last_result = self.cbf.filter(self.data, clipped)
        return self.last_result.u

    def start_step(self) -> None:
        """Start measuring V for the env step about to be simulated (before ``env.step``)."""
        self.steps.start()

    def step_info(
        self, nominal_action: Array, env_info: dict[str, Any] | None = None
    ) -> dict[str, Any]:
        """``{"cbf": ..., "cost": ...}`` of the env step just simulated (after ``env.step``).

        ``info["cost"]`` never hides a violation: it is the maximum of the wrapper's own
        measurement and the env's own ``cost`` in ``env_info`` (the env's info of this step),
        which stays under ``info["env_cost"]``."""
        min_V = self.steps.finish()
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
            "constraint_force": result.constraint_force,
            "nominal_action": nominal_action,
            "action": result.u,
        }
        cost = 1.0 if min_V < 0.0 else 0.0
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
        obs, reward, terminated, truncated, info = self.env.step(self._filter_checked(nominal))
        return obs, reward, terminated, truncated, {**info, **self.step_info(nominal, info)}


class StepRecorder:
    """The least V [m] over the physics steps of one env step, recomputed from the state after
    each (``SafetyMonitor``: MuJoCo's geometry, not the filter's belief).

    ``watched``: a watcher records after every physics step; otherwise ``finish`` measures the
    state after the env step. Either way ``finish`` refuses (``UnsupportedModelError``) an env
    step whose simulated time shows more physics steps than were measured: a violation between
    them would go uncounted."""

    def __init__(self, monitor: SafetyMonitor, data: mujoco.MjData) -> None:
        self.monitor, self.data = monitor, data
        self.watched = False
        self.min_V = np.inf
        self._time = 0.0  # data.time at the start of the env step [s]
        self._count = 0  # physics steps measured in this env step

    def start(self) -> None:
        self.min_V, self._count = np.inf, 0
        self._time = float(self.data.time)

    def record(self) -> None:
        self.min_V = min(self.min_V, self.monitor.distance(self.data))
        self._count += 1

    def finish(self) -> float:
        """The step's least V [m]."""
        elapsed = float(self.data.time) - self._time
        dt = float(self.monitor.model.opt.timestep)
        if not self.watched:
            if not elapsed > 0.5 * dt:  # no physics step to be seen: reset back within the step
                raise UnsupportedModelError(
                    "the env was reset within its step (e.g. a vector env's same-step autoreset) "
                    "before V could be measured after its physics step, and it is not a Gymnasium "
                    "MujocoEnv, whose physics steps the wrapper watches; use a MujocoEnv or "
                    "autoreset_mode=NEXT_STEP"
                )
            self.record()
        if elapsed > (self._count + 0.5) * dt:
            raise UnsupportedModelError(
                f"the env step simulated {elapsed!r} s, more than the {self._count} physics "
                "step(s) after which V was measured; the wrapper watches "
                "gymnasium.envs.mujoco.MujocoEnv's _step_mujoco_simulation, so step the physics "
                "through it (do_simulation), or step one physics step per env step"
            )
        return self.min_V


class _PhysicsStepWatcher:
    """Stands in for ``MujocoEnv._step_mujoco_simulation``: the physics steps one at a time, V
    measured after each. A class rather than a closure so that the wrapped env pickles."""

    def __init__(self, steps: StepRecorder, base: Any) -> None:
        self.steps, self.base = steps, base
        # another watcher already installed on this env (a second wrapper) stays in the chain
        self.inner: Callable[[Any, int], None] | None = base.__dict__.get("_step_mujoco_simulation")

    def __call__(self, ctrl: Any, n_frames: int) -> None:
        for _ in range(n_frames):
            if self.inner is not None:
                self.inner(ctrl, 1)
            else:
                type(self.base)._step_mujoco_simulation(self.base, ctrl, 1)
            self.steps.record()
