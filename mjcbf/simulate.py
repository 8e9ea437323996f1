"""Run a scenario of Sec. 5 (PD nominal control, with or without the CBF), or any registered
Gymnasium MuJoCo env under a policy (:func:`run_env`), and record every physics step."""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from mjcbf.envs.scenarios import Scenario, get_scenario
from mjcbf.envs.two_link_arm import TwoLinkArmEnv
from mjcbf.episode import simulate_episode
from mjcbf.errors import InvalidParameterError, UnknownNameError, UnsupportedModelError
from mjcbf.policies import Policy, adversarial_policy, random_policy
from mjcbf.safety.barriers import Sphere
from mjcbf.safety.controllers import PDController
from mjcbf.safety.filter import CBFFilter
from mjcbf.safety.geometry import Geom, Subtree, resolve_robot
from mjcbf.safety.monitor import SafetyMonitor
from mjcbf.safety.wrapper import SafeActionWrapper
from mjcbf.validate import flag, positive, require

Array = NDArray[np.float64]
# summary.json keys every run writes (design.md's contract; paper runs add scenario and final_q,
# env runs env, robot and obstacles)
SUMMARY_KEYS = (
    "filter",
    "steps",
    "duration_s",
    "min_V",
    "min_h",
    "violation_steps",
    "filter_active_steps",
    "max_correction",
    "final_V",
)
TRAJECTORY_KEYS = ("t", "q", "qd", "u_nominal", "u", "h", "V", "active")


@dataclass(frozen=True)
class RunConfig:
    """How to run a scenario.

    Attributes:
        scenario: Name in ``mjcbf.envs.scenarios.SCENARIOS``.
        filtered: Apply the CBF filter (SafeActionWrapper) to the PD action.
        duration: Simulated time [s]; None = the scenario's (60 s).
        time_headway: τ_d [s]. alpha: γ of α(h̃) = γ h̃ [1/s].
        discretization: "sampled" (default) or "continuous" (the paper's condition as printed).
        shield: The braking shield (``mjcbf.safety.shield``): "off" by default here — the
            paper's set-up stays far inside the arm's ±100 N m (measured over 60 s: max |τ|
            0.2 N m in ``paper``, 9.1 N m in ``paper-vertical``), so the shield would never act
            and only cost time; "on" turns it on.
    """

    scenario: str = "paper"
    filtered: bool = True
    duration: float | None = None
    time_headway: float = 1.8
    alpha: float = 1.0
    discretization: str = "sampled"
    shield: str = "off"


@dataclass
class Run:
    """One simulated run: its scenario, the per-step trajectory and the summary."""

    scenario: Scenario
    config: RunConfig
    trajectory: dict[str, Array]
    summary: dict[str, Any]
    timestep: float
    env: TwoLinkArmEnv

    @property
    def name(self) -> str:
        """The scenario's name (what the run is of, in labels and titles)."""
        return self.scenario.name


def _safe(
    env: Any, obstacles: Sequence[Any], config: RunConfig | EnvConfig, **where: Any
) -> SafeActionWrapper:
    """``env`` behind the filter that ``config`` describes (τ_d, α, condition, shield)."""
    return SafeActionWrapper(
        env,
        obstacles,
        time_headway=config.time_headway,
        alpha=config.alpha,
        discretization=config.discretization,
        shield=config.shield,
        **where,
    )


MAX_DURATION = 3600.0
"""Longest run [s]: its trajectory is kept in memory (3.6 million rows at 1 ms)."""


def control_steps(duration: float, period: float, what: str) -> int:
    """Control steps of a run of ``duration`` [s] at ``period`` [s]: ``round(duration /
    period)``, at least one.

    Raises:
        InvalidParameterError: ``duration`` is shorter than one control period of ``what``
            (the message names that minimum) or longer than :data:`MAX_DURATION`.
    """
    duration = positive("duration", duration, "[s]")
    if not period * (1.0 - 1e-9) <= duration <= MAX_DURATION:
        raise InvalidParameterError(
            f"duration must be at least one control period of {what} ({period:g} s) and at "
            f"most {MAX_DURATION:g} s, got {duration!r}"
        )
    return max(1, round(duration / period))


def run_scenario(config: RunConfig, progress: bool = True) -> Run:
    """Simulate ``config`` with one PD/filter call per physics step (RK4, 1 ms).

    Row k of the trajectory is the state at t = (k+1)·dt after physics step k, the actions
    (nominal and applied) of that step, and h̃ and V recomputed from that state. The env is
    closed at the end (its model and data stay readable in ``Run.env``), also when the run
    fails.
    """
    require("config", config, RunConfig, "a mjcbf.simulate.RunConfig")
    flag("config.filtered", config.filtered)
    progress = flag("progress", progress)
    scenario = get_scenario(config.scenario)
    duration = positive(
        "duration", scenario.duration if config.duration is None else config.duration, "[s]"
    )
    base = TwoLinkArmEnv(
        m1=scenario.m1,
        m2=scenario.m2,
        l1=scenario.l1,
        l2=scenario.l2,
        gravity=scenario.gravity,
        obstacle_center=scenario.obstacle_center,
        obstacle_radius=scenario.obstacle_radius,
        render_mode="rgb_array",
    )
    try:  # closed however the run ends (its renderer, once made, holds a GL context)
        obstacles = (Sphere(center=scenario.obstacle_center, radius=scenario.obstacle_radius),)
        env: Any = _safe(base, obstacles, config) if config.filtered else base
        # measures h̃ and V only
        meter = CBFFilter(
            base.model, obstacles, time_headway=config.time_headway, alpha=config.alpha
        )
        env.reset(seed=0, options={"scenario": scenario.name})
        model, data = base.model, base.data
        controller = PDController(model, scenario.reference, kp=scenario.kp, kd=scenario.kd)
        dt = model.opt.timestep
        n = control_steps(duration, dt, scenario.name)
        rec = {
            "t": np.zeros(n),
            "q": np.zeros((n, model.nq)),
            "qd": np.zeros((n, model.nv)),
            "u_nominal": np.zeros((n, model.nu)),
            "u": np.zeros((n, model.nu)),
            "h": np.zeros(n),
            "V": np.zeros(n),
            "active": np.zeros(n, dtype=bool),
        }
        clearance = meter.clearance  # h̃ and V of every barrier, without the rows
        h_all, V_all = np.zeros(clearance.size), np.zeros(clearance.size)
        infeasible = 0
        filter_times = []
        mujoco.mj_forward(model, data)
        label = f"{scenario.name} {'filtered' if config.filtered else 'unfiltered'}"
        start = time.perf_counter()
        for k in tqdm(range(n), desc=label, unit="step", disable=not progress, mininterval=0.5):
            u_nominal = controller(data)
            if config.filtered:
                tic = time.perf_counter()
                env.step(u_nominal)
                filter_times.append(time.perf_counter() - tic)
                result = env.last_result
                rec["u"][k], rec["active"][k] = result.u, result.active
                infeasible += not result.feasible
            else:
                env.step(u_nominal)
                rec["u"][k] = u_nominal
            mujoco.mj_forward(model, data)
            clearance.headways(data, meter.tau_d, h_all, V_all, True)
            rec["t"][k] = (k + 1) * dt
            rec["q"][k], rec["qd"][k] = data.qpos, data.qvel
            rec["u_nominal"][k] = u_nominal
            rec["h"][k], rec["V"][k] = float(np.min(h_all)), float(np.min(V_all))
        wall = time.perf_counter() - start
        correction = np.linalg.norm(rec["u"] - rec["u_nominal"], axis=1)
        median_us = float(np.median(filter_times) * 1e6) if filter_times else None
        summary = {
            "scenario": scenario.name,
            "filter": config.filtered,
            "steps": n,
            "duration_s": n * dt,
            "timestep_s": dt,
            "time_headway_s": config.time_headway,
            "alpha_per_s": config.alpha,
            "discretization": config.discretization if config.filtered else None,
            "min_V": float(rec["V"].min()),
            "min_h": float(rec["h"].min()),
            "violation_steps": int(np.count_nonzero(rec["V"] < 0.0)),
            "filter_active_steps": int(np.count_nonzero(rec["active"])),
            "infeasible_steps": int(infeasible),
            "max_correction": float(correction.max()),
            "final_q": rec["q"][-1].tolist(),
            "final_V": float(rec["V"][-1]),
            "wall_time_s": wall,
            "wrapped_step_median_us": median_us,
        }
    finally:
        base.close()
    return Run(scenario, config, rec, summary, dt, base)


# --- any registered Gymnasium MuJoCo env --------------------------------------------------------
ENV_TRAJECTORY_KEYS = (
    "t",
    "qpos",
    "qvel",
    "mocap_pos",
    "mocap_quat",
    "u_nominal",
    "u",
    "h",
    "V",
    "active",
    "fromto",
)
"""Keys of an env run's ``trajectory.npz``, one row per physics step (see :func:`run_env`)."""

POLICIES = ("adversarial", "random")
ENV_TIME_HEADWAY, ENV_ALPHA = 0.2, 10.0  # [s], [1/s]: the defaults for an env run
DEFAULT_ENV_DURATION = 2.0  # [s] when the env's spec has no episode length


@dataclass(frozen=True)
class EnvConfig:
    """How to run a registered Gymnasium MuJoCo env.

    Attributes:
        env_id: A registered id whose env is a MuJoCo env with Box actions (its ctrl), e.g.
            "mjcbf/Arm7-v0" or "Reacher-v5".
        obstacles: Names of the model's geoms to keep out of (``mjcbf.Geom``), at least one.
        robot: A body: every collision geom of its subtree is kept out (``mjcbf.Subtree``).
        point: Or a site or body: only that point is kept out. Exactly one of robot, point.
        filtered: Filter the policy's action through ``SafeActionWrapper``.
        duration: Simulated time [s]; None = the env's episode (``max_episode_steps`` control
            steps of its spec), else :data:`DEFAULT_ENV_DURATION`.
        time_headway: τ_d [s]. alpha: γ of α(h̃) = γ h̃ [1/s].
        discretization: "sampled" (default) or "continuous".
        shield: The braking shield, "off" (default) or "on" (or "auto"), as for the wrapper.
        policy: "adversarial" or "random" (see :func:`make_policy`).
        seed: Seed of the env's reset and of the random policy.
    """

    env_id: str
    obstacles: tuple[str, ...]
    robot: str | None = None
    point: str | None = None
    filtered: bool = True
    duration: float | None = None
    time_headway: float = ENV_TIME_HEADWAY
    alpha: float = ENV_ALPHA
    discretization: str = "sampled"
    shield: str = "off"
    policy: str = "adversarial"
    seed: int = 0


@dataclass
class EnvRun:
    """One simulated env run: the per-physics-step trajectory and the summary."""

    config: EnvConfig
    trajectory: dict[str, Array]
    summary: dict[str, Any]
    timestep: float
    env: Any  # the unwrapped MuJoCo env (model, data; its state is the run's last)

    @property
    def name(self) -> str:
        """The env id (what the run is of, in labels and titles)."""
        return self.config.env_id


AnyRun = Run | EnvRun


def make_env(env_id: str) -> Any:
    """``gymnasium.make(env_id).unwrapped``, checked to be a MuJoCo env with Box actions.

    Raises:
        UnknownNameError: No env is registered under ``env_id`` (one line, Gymnasium's reason).
        UnsupportedModelError: The env is not a MuJoCo env with a Box action space of its ctrl.
    """
    import gymnasium as gym

    import mjcbf  # noqa: F401  (registers the mjcbf/ ids)

    try:
        env = gym.make(env_id).unwrapped
    except gym.error.Error as err:
        reason = " ".join(str(err).split())
        raise UnknownNameError(f"cannot make env {env_id!r}: {reason}") from err
    model, data = getattr(env, "model", None), getattr(env, "data", None)
    if not isinstance(model, mujoco.MjModel) or not isinstance(data, mujoco.MjData):
        raise UnsupportedModelError(
            f"env {env_id!r} is not a MuJoCo env (its unwrapped env has no mujoco.MjModel model "
            "and mujoco.MjData data)"
        )
    space = env.action_space
    if not isinstance(space, gym.spaces.Box) or space.shape != (model.nu,):
        raise UnsupportedModelError(
            f"env {env_id!r}'s actions must be its ctrl (a Box of shape ({model.nu},)), got {space}"
        )
    return env


def make_policy(config: EnvConfig, env: Any, robot: tuple[int, ...] | None, n_ctrl: int) -> Policy:
    """The nominal policy of an env run, from the env's state after its reset: "adversarial"
    (``mjcbf.policies.adversarial_policy`` through the first obstacle geom) or "random"
    (``mjcbf.policies.random_policy`` from ``config.seed``)."""
    if config.policy == "random":
        return random_policy(env, np.random.default_rng(config.seed), n_ctrl)
    obstacle = env.model.geom(config.obstacles[0]).id
    return adversarial_policy(env, obstacle, robot, config.point)


def _check_env_config(config: EnvConfig) -> None:
    if (config.robot is None) == (config.point is None):
        raise InvalidParameterError(
            "give the robot as robot= (a body: its subtree's collision geoms) or point= (a site "
            f"or body), exactly one; got robot={config.robot!r}, point={config.point!r}"
        )
    if not config.obstacles:
        raise InvalidParameterError("give at least one obstacle geom (obstacles=)")
    if config.policy not in POLICIES:
        raise InvalidParameterError(
            f"policy must be one of {', '.join(POLICIES)}, got {config.policy!r}"
        )
    seed = config.seed
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise InvalidParameterError(f"seed must be an integer >= 0, got {seed!r}")


def _env_duration(config: EnvConfig, period: float) -> float:
    if config.duration is not None:
        return positive("duration", config.duration, "[s]")
    import gymnasium as gym

    steps = gym.spec(config.env_id).max_episode_steps  # the unwrapped env's spec has none
    return DEFAULT_ENV_DURATION if not steps else float(steps) * period


def run_env(config: EnvConfig, progress: bool = True) -> EnvRun:
    """Simulate ``config``: reset the env with ``config.seed``, then per control step
    ``mj_forward``, policy → û, the filter (``SafeActionWrapper.filter_action``, when filtered)
    → u, ``data.ctrl = u`` and ``frame_skip`` ``mj_step`` calls.

    After every physics step, row k of the trajectory records t = (k+1)·dt, ``qpos``, ``qvel``,
    ``mocap_pos``, ``mocap_quat`` (so moved obstacles replay), the actions of its control step
    (``u_nominal``, ``u``, ``active``: held over the period), V (the ground truth:
    ``SafetyMonitor`` over every robot-obstacle pair), h̃ (min over the barriers of V + τ_d V̇)
    and ``fromto``: the witness segment [m] (robot geom → obstacle geom) of the barrier of least
    V when that is a geom pair, else NaN. Shape (6,) per row.

    The env is closed at the end (its model and data stay readable in ``EnvRun.env``), also
    when the run fails.

    Raises:
        MjcbfError: An unknown env, body, site or geom (the message lists the valid names), or
            a config the filter refuses; raised before anything is simulated.
    """
    _check_env_config(config)
    env = make_env(config.env_id)
    try:
        return _run_env(config, env, progress)
    finally:
        env.close()


def _run_env(config: EnvConfig, env: Any, progress: bool) -> EnvRun:
    """``run_env`` on the env made for it."""
    model = env.model
    obstacles = [Geom(name) for name in config.obstacles]
    robot = None if config.robot is None else Subtree(config.robot)
    where: dict[str, Any] = {"point": config.point, "robot": robot}
    monitor = SafetyMonitor(model, obstacles, **where)  # validates every name
    tau_d, gamma = config.time_headway, config.alpha
    # measures h̃ and the nearest barrier only
    meter = CBFFilter(model, obstacles, time_headway=tau_d, alpha=gamma, shield="off", **where)
    wrapper = _safe(env, obstacles, config, **where) if config.filtered else None
    robot_geoms = None if robot is None else resolve_robot(model, robot)
    env.reset(seed=config.seed)
    if wrapper is not None:
        wrapper.cbf.reset()
    dt = float(model.opt.timestep)
    n_sub = int(getattr(env, "frame_skip", 1))
    duration = _env_duration(config, dt * n_sub)
    n_ctrl = control_steps(duration, dt * n_sub, config.env_id)
    n = n_ctrl * n_sub
    policy = make_policy(config, env, robot_geoms, n_ctrl)
    state: dict[str, Array] = {  # of every physics step, recorded by after_physics_step
        "qpos": np.zeros((n, model.nq)),
        "qvel": np.zeros((n, model.nv)),
        "mocap_pos": np.zeros((n, model.nmocap, 3)),
        "mocap_quat": np.zeros((n, model.nmocap, 4)),
        "h": np.zeros(n),
        "fromto": np.full((n, 6), np.nan),
    }
    clearance = meter.clearance
    h_all, V_all = np.zeros(clearance.size), np.zeros(clearance.size)

    def record(row: int, d: mujoco.MjData) -> None:
        mujoco.mj_forward(model, d)
        clearance.headways(d, meter.tau_d, h_all, V_all, True)
        state["h"][row] = float(np.min(h_all))
        state["fromto"][row] = clearance.segment(d, int(np.argmin(V_all)))
        state["qpos"][row], state["qvel"][row] = d.qpos, d.qvel
        state["mocap_pos"][row], state["mocap_quat"][row] = d.mocap_pos, d.mocap_quat

    label = f"{config.env_id} {'filtered' if config.filtered else 'unfiltered'}"
    start = time.perf_counter()
    run = simulate_episode(
        env,
        policy,
        monitor.distance,  # V: mj_kinematics, the xpos of the new state
        n_ctrl,
        wrapper,
        clip=True,
        after_physics_step=record,
        progress=label if progress else None,
    )
    wall = time.perf_counter() - start
    rows: dict[str, Array] = {
        **state,
        "t": (np.arange(n, dtype=np.float64) + 1.0) * dt,
        "V": run.measured,
        "u_nominal": np.repeat(run.u_nominal, n_sub, axis=0),  # held over the control period
        "u": np.repeat(run.u, n_sub, axis=0),
        "active": np.repeat(run.active, n_sub),
    }
    rec = {key: rows[key] for key in ENV_TRAJECTORY_KEYS}
    correction = np.linalg.norm(rec["u"] - rec["u_nominal"], axis=1)
    summary = {
        "env": config.env_id,
        "filter": config.filtered,
        "robot": config.robot,
        "point": config.point,
        "obstacles": list(config.obstacles),
        "policy": config.policy,
        "seed": config.seed,
        "steps": n,
        "control_steps": n_ctrl,
        "duration_s": n * dt,
        "timestep_s": dt,
        "control_period_s": n_sub * dt,
        "time_headway_s": config.time_headway,
        "alpha_per_s": config.alpha,
        "discretization": config.discretization if config.filtered else None,
        "shield": config.shield if config.filtered else None,
        "min_V": float(rec["V"].min()),
        "min_h": float(rec["h"].min()),
        "violation_steps": int(np.count_nonzero(rec["V"] < 0.0)),
        "filter_active_steps": int(np.count_nonzero(rec["active"])),
        "infeasible_steps": run.tally.infeasible,
        "shielded_steps": run.tally.shielded if config.filtered else None,
        "max_correction": float(correction.max()),
        "final_qpos": rec["qpos"][-1].tolist(),
        "final_V": float(rec["V"][-1]),
        "wall_time_s": wall,
        "filter_median_us": float(np.median(run.filter_ns)) / 1e3 if wrapper is not None else None,
    }
    return EnvRun(config, rec, summary, dt, env)


def save_run(run: Run | EnvRun, out: Path) -> None:
    """Write ``summary.json`` and ``trajectory.npz`` (keys ``TRAJECTORY_KEYS``, or
    ``ENV_TRAJECTORY_KEYS`` for an env run) into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(run.summary, indent=2) + "\n")
    np.savez_compressed(out / "trajectory.npz", **run.trajectory)  # type: ignore[arg-type]
