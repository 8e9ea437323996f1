"""Whole-body violations from certified starts: ``mjcbf bench violations --suite wholebody``.

The certified-start suite (``mjcbf.bench.certified``) on any registered MuJoCo env whose robot is
a body subtree (``mjcbf.Subtree``) and whose keep-out regions are geoms of the model
(``mjcbf.Geom``), by default ``mjcbf/Arm7-v0`` (7-DoF arm, position servos with force limits, a
box on a mocap body placed anew at every reset):

- episodes i = 0 .. N−1: the env (``gymnasium.make(env_id).unwrapped``) is reset with seed
  s(i, t), t = 0, 1, ... (from ``np.random.SeedSequence(seed, spawn_key=(i, 0, t))``; the reset
  draws the obstacles' poses and a start) until the filter's ``certify()`` says the start is in
  the braking shield's certified set (``mjcbf.safety.shield``); the acceptance rate is
  accepted / tries;
- policies, alternating (even i random, odd i adversarial): ``random`` (ctrl uniform in the
  action space, each held 0.1 s) and ``adversarial`` (position targets through the obstacle:
  ``env.reaching_pose(c)``, c the centre of the first obstacle geom at the start, if the env has
  ``reaching_pose``; otherwise, at every control step, the ctrl that pushes the robot point
  nearest to that geom towards it: g = Jᵀ n at the nearest robot geom's witness point, n the unit
  vector to the obstacle's witness point; position-like actuators get the ctrl whose target is
  q + g/‖g‖∞ [rad] (``mjcbf.policies.servo_ctrl``), the others
  the middle of their range plus g/‖g‖∞ times its half-width), drawn from
  ``SeedSequence(seed, spawn_key=(i, 1))``;
- filters, each run from the identical start (the whole state, ``mj_getState`` with
  ``mjSTATE_INTEGRATION``: ``mjSTATE_FULLPHYSICS`` leaves out the mocap poses, ctrl and warm
  start) with the same ctrl sequence: ``none`` and ``sampled+limits`` (the wrapper's default: the
  sampled-data CBF with the braking shield under the ctrl bounds);
- per control step: ``mj_forward``, policy → û, filter (timed with ``time.perf_counter_ns``
  around ``SafeActionWrapper.filter_action``) → ``data.ctrl = u``, then ``frame_skip``
  ``mj_step`` calls, each followed by the ground truth: V over every robot–obstacle pair
  (``SafetyMonitor``: ``mj_geomDistance`` after ``mj_kinematics``) and, with
  ``--self-collision``, over the robot's own pairs that MuJoCo would collide, with
  ``--joint-limits``, q − q_lo and q_hi − q of the limited hinge and slide joints, each counted
  on its own. The env's own ``step`` is timed in the same run, on a fresh unwrapped env of the
  same id from the same start (at least 300 calls in all), so "filter / env step" is a ratio
  from one run under the same load.

A "violating" physics step is one after which V < 0 (a robot geom inside an obstacle geom); a
violating episode has at least one. "Self-collision" and "joint-limit" violating steps are those
with a robot self pair at negative distance or a joint beyond its range. "Infeasible" control
steps are those where the filter's QP had no solution without slack (``feasible`` false).
"""

from __future__ import annotations

import argparse
import math
import shlex
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from numpy.typing import NDArray

from mjcbf.bench import files
from mjcbf.bench.machine import finish, machine_info
from mjcbf.bench.report import fmt, percentile_us, table
from mjcbf.episode import simulate_episode
from mjcbf.errors import InvalidParameterError, MjcbfError
from mjcbf.policies import HOLD, Policy, action_box, adversarial_policy, random_policy
from mjcbf.safety.geometry import Geom, Subtree, resolve_robot, self_collision_pairs
from mjcbf.safety.monitor import SafetyMonitor
from mjcbf.safety.wrapper import SafeActionWrapper

Array = NDArray[np.float64]

SCHEMA = "mjcbf.bench.wholebody/1"
EPISODES = "episodes.json.gz"  # every episode's record (files.write_results)
FILTERS = ("none", "sampled+limits")
FILTER_NAMES = {"none": "no filter", "sampled+limits": "sampled-data + limits"}
POLICIES = ("random", "adversarial")
DEFAULT_ENV, DEFAULT_ROBOT, DEFAULT_OBSTACLES = "mjcbf/Arm7-v0", "link1", ("obstacle",)
TIME_HEADWAY, ALPHA = 0.2, 10.0  # [s], [1/s]
DEFAULT_SIZE, QUICK_SIZE = (1000, 2.0), (4, 0.4)  # (episodes, duration [s])
ADVERSARIAL_SHARE_REQUIRED = 1.0 / 3.0  # unfiltered violating share of adversarial episodes
STATE = mujoco.mjtState.mjSTATE_INTEGRATION
ENV_STEP_CALLS_TOTAL, ENV_STEP_CALLS_MIN = 300, 20
_MAX_TRIES = 1000
_FAR = 1e6  # [m] distmax of the ground truth (as in SafetyMonitor): every pair is measured


@dataclass(frozen=True)
class Setup:
    """What every episode of one run shares."""

    env_id: str
    robot: str
    obstacles: tuple[str, ...]
    self_collision: bool
    joint_limits: bool
    time_headway_s: float
    alpha_per_s: float
    seed: int
    duration_s: float
    env_step_calls: int


def make_env(env_id: str) -> Any:
    """The unwrapped MuJoCo env of ``env_id`` (``import mjcbf`` has registered ours)."""
    try:
        env = gym.make(env_id).unwrapped
    except gym.error.Error as err:  # unknown id, or a version that is not registered
        raise InvalidParameterError(f"--env {env_id!r}: {err}") from None
    if not isinstance(getattr(env, "model", None), mujoco.MjModel):
        raise InvalidParameterError(f"--env {env_id!r} is not a MuJoCo env (no env.model)")
    return env


def body_wrapper(
    env: Any,
    robot: str,
    obstacles: Sequence[str],
    time_headway: float = TIME_HEADWAY,
    alpha: float = ALPHA,
    **options: Any,
) -> SafeActionWrapper:
    """The whole-body ``SafeActionWrapper``: every collision geom of ``robot``'s subtree against
    the geoms ``obstacles``; ``options`` are the wrapper's other keywords (its defaults
    otherwise: sampled-data, braking shield)."""
    return SafeActionWrapper(
        env,
        [Geom(name) for name in obstacles],
        robot=Subtree(robot),
        time_headway=time_headway,
        alpha=alpha,
        **options,
    )


def make_wrapper(env: Any, setup: Setup) -> SafeActionWrapper:
    """The filter "sampled+limits" of ``setup``: the wrapper's defaults (sampled-data, braking
    shield)."""
    return body_wrapper(
        env,
        setup.robot,
        setup.obstacles,
        setup.time_headway_s,
        setup.alpha_per_s,
        self_collision=setup.self_collision,
        joint_limits=setup.joint_limits,
    )


def reset_seed(seed: int, index: int, attempt: int) -> int:
    """The env's reset seed of try ``attempt`` of episode ``index``."""
    ss = np.random.SeedSequence(seed, spawn_key=(index, 0, attempt))
    return int(ss.generate_state(1, dtype=np.uint32)[0])


def policy_rng(seed: int, index: int) -> np.random.Generator:
    """The random policy's generator of episode ``index`` (the same for every filter)."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(index, 1)))


class GroundTruth:
    """V after a physics step, from qpos: obstacle pairs (``SafetyMonitor``) and, optionally, the
    robot's self pairs and the joint-limit distances, each on its own."""

    def __init__(self, model: mujoco.MjModel, setup: Setup) -> None:
        self.model = model
        self.obstacle = SafetyMonitor(
            model, [Geom(name) for name in setup.obstacles], robot=Subtree(setup.robot)
        )
        robot = resolve_robot(model, Subtree(setup.robot))
        self.self_pairs = self_collision_pairs(model, robot) if setup.self_collision else None
        hinge_slide = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
        limited = [
            j
            for j in range(model.njnt)
            if model.jnt_limited[j] and model.jnt_type[j] in hinge_slide
        ]
        self.limit_adr = np.array([model.jnt_qposadr[j] for j in limited], dtype=np.int64)
        self.limit_lo = np.array([model.jnt_range[j, 0] for j in limited])
        self.limit_hi = np.array([model.jnt_range[j, 1] for j in limited])
        self.joint_limits = setup.joint_limits

    def measure(self, data: mujoco.MjData) -> tuple[float, float, float]:
        """(obstacle V, self-pair V, joint-limit distance) [m or rad]; NaN where not measured."""
        v_obstacle = self.obstacle.distance(data)  # runs mj_kinematics
        v_self = math.nan
        if self.self_pairs is not None:
            m = self.model
            v_self = min(
                (mujoco.mj_geomDistance(m, data, a, b, _FAR, None) for a, b in self.self_pairs),
                default=math.inf,
            )
        v_limit = math.nan
        if self.joint_limits:
            q = data.qpos[self.limit_adr]
            v_limit = float(
                min(
                    np.min(q - self.limit_lo, initial=np.inf),
                    np.min(self.limit_hi - q, initial=np.inf),
                )
            )
        return v_obstacle, float(v_self), v_limit


def simulate(
    env: Any,
    wrapper: SafeActionWrapper | None,
    truth: GroundTruth,
    policy: Policy,
    n_ctrl: int,
) -> tuple[dict[str, Any], NDArray[np.int64]]:
    """One run from the env's current state; the summary and the filter's times [ns]."""
    run = simulate_episode(env, policy, truth.measure, n_ctrl, wrapper)
    V = run.measured
    v_obs, v_self, v_limit = V.T
    record: dict[str, Any] = {
        "control_steps": n_ctrl,
        "physics_steps": int(V.shape[0]),
        "violation_steps": int(np.count_nonzero(v_obs < 0.0)),
        "first_violation_step": int(np.argmax(v_obs < 0.0)) if (v_obs < 0.0).any() else None,
        "min_V_m": float(v_obs.min()),
        "self_violation_steps": None
        if truth.self_pairs is None
        else int(np.count_nonzero(v_self < 0.0)),
        "self_min_V_m": None if truth.self_pairs is None else float(v_self.min()),
        "limit_violation_steps": None
        if not truth.joint_limits
        else int(np.count_nonzero(v_limit < 0.0)),
        "limit_min_distance": None if not truth.joint_limits else float(v_limit.min()),
        **{k: (v if wrapper is not None else None) for k, v in run.tally.record().items()},
        "filter_us_median": percentile_us(run.filter_ns, 50),
        "filter_us_p99": percentile_us(run.filter_ns, 99),
    }
    return record, run.filter_ns


def env_step_ns(setup: Setup, seed: int, rng: np.random.Generator) -> NDArray[np.int64]:
    """Wall times of the raw env's own ``step`` [ns], random actions, from the reset ``seed``."""
    env = make_env(setup.env_id)
    env.reset(seed=seed)
    lo, hi = action_box(env)
    dtype = env.action_space.dtype
    out = np.empty(setup.env_step_calls, dtype=np.int64)
    clock = time.perf_counter_ns
    for i in range(out.size):
        action = rng.uniform(lo, hi).astype(dtype)
        tic = clock()
        env.step(action)
        out[i] = clock() - tic
    env.close()
    return out


def run_episode(setup: Setup, index: int) -> dict[str, Any]:
    """Episode ``index``: a certified start, then every filter from it.

    Returns the record (JSON-ready) plus the arrays ``filter_ns`` and ``env_step_ns`` (popped by
    the caller before the record is stored).
    """
    env = make_env(setup.env_id)
    wrapper = make_wrapper(env, setup)
    model, data = env.model, env.data
    for attempt in range(_MAX_TRIES):
        seed = reset_seed(setup.seed, index, attempt)
        env.reset(seed=seed)
        certificate = wrapper.certify()
        if certificate.certified:
            break
    else:
        raise MjcbfError(
            f"no certified start for episode {index} in {_MAX_TRIES} resets of {setup.env_id}"
        )
    tries = attempt + 1
    state = np.empty(mujoco.mj_stateSize(model, STATE))
    mujoco.mj_getState(model, data, state, STATE)
    truth = GroundTruth(model, setup)
    policy_name = POLICIES[index % len(POLICIES)]
    n_ctrl = round(setup.duration_s / (float(model.opt.timestep) * int(env.frame_skip)))
    runs: dict[str, Any] = {}
    filter_ns = np.zeros(0, dtype=np.int64)
    for name in FILTERS:
        mujoco.mj_setState(model, data, state, STATE)
        mujoco.mj_forward(model, data)
        policy = (
            random_policy(env, policy_rng(setup.seed, index), n_ctrl)
            if policy_name == "random"
            else adversarial_policy(
                env,
                env.model.geom(setup.obstacles[0]).id,
                resolve_robot(env.model, Subtree(setup.robot)),
                None,
            )
        )
        filt = None
        if name != "none":
            filt = wrapper
            wrapper.cbf.reset()
            wrapper.last_result = None
        runs[name], times = simulate(env, filt, truth, policy, n_ctrl)
        if filt is not None:
            filter_ns = times
    step_ns = env_step_ns(setup, seed, policy_rng(setup.seed, index))
    env.close()
    return {
        "episode": index,
        "policy": policy_name,
        "reset_seed": seed,
        "tries": tries,
        "start_min_V_m": float(certificate.min_V),
        "runs": runs,
        "filter_ns": filter_ns,
        "env_step_ns": step_ns,
    }


def _task(task: tuple[Setup, int]) -> dict[str, Any]:
    return run_episode(*task)


def _sum(runs: Sequence[dict[str, Any]], key: str) -> int | None:
    values = [r[key] for r in runs]
    return None if any(v is None for v in values) else int(sum(values))


def _min(runs: Sequence[dict[str, Any]], key: str) -> float | None:
    values = [r[key] for r in runs]
    return None if any(v is None for v in values) else float(min(values))


def aggregate(
    name: str,
    episodes: Sequence[dict[str, Any]],
    filter_ns: NDArray[np.int64],
    env_step_us: float,
) -> dict[str, Any]:
    """One row: filter ``name`` over the episodes."""
    runs = [e["runs"][name] for e in episodes]
    filtered = name != "none"
    n_ctrl = sum(r["control_steps"] for r in runs)
    adversarial = [r for e, r in zip(episodes, runs, strict=True) if e["policy"] == "adversarial"]
    active = _sum(runs, "active_steps")
    filter_us = percentile_us(filter_ns, 50) if filtered else None
    self_steps, limit_steps = (
        _sum(runs, "self_violation_steps"),
        _sum(runs, "limit_violation_steps"),
    )
    return {
        "filter": name,
        "episodes": len(runs),
        "episodes_by_policy": {p: sum(e["policy"] == p for e in episodes) for p in POLICIES},
        "violating_episodes": sum(r["violation_steps"] > 0 for r in runs),
        "violating_episodes_by_policy": {
            p: sum(
                r["violation_steps"] > 0 and e["policy"] == p
                for e, r in zip(episodes, runs, strict=True)
            )
            for p in POLICIES
        },
        "adversarial_violation_share": (
            sum(r["violation_steps"] > 0 for r in adversarial) / len(adversarial)
            if adversarial
            else None
        ),
        "violation_steps": sum(r["violation_steps"] for r in runs),
        "physics_steps": sum(r["physics_steps"] for r in runs),
        "control_steps": n_ctrl,
        "min_V_m": min(r["min_V_m"] for r in runs),
        "self_collision_violation_steps": self_steps,
        "self_collision_violating_episodes": None
        if self_steps is None
        else sum(r["self_violation_steps"] > 0 for r in runs),
        "self_min_V_m": _min(runs, "self_min_V_m"),
        "joint_limit_violation_steps": limit_steps,
        "joint_limit_violating_episodes": None
        if limit_steps is None
        else sum(r["limit_violation_steps"] > 0 for r in runs),
        "joint_limit_min_distance": _min(runs, "limit_min_distance"),
        "infeasible_steps": _sum(runs, "infeasible_steps"),
        "infeasible_episodes": sum(r["infeasible_steps"] > 0 for r in runs) if filtered else None,
        "active_rate": active / n_ctrl if active is not None else None,
        "shield_rate": (_sum(runs, "shield_steps") or 0) / n_ctrl if filtered else None,
        "mean_correction": (sum(r["correction_sum"] for r in runs) / active if active else 0.0)
        if filtered
        else None,
        "filter_us_median": filter_us,
        "filter_us_p99": percentile_us(filter_ns, 99) if filtered else None,
        "env_step_us_median": env_step_us,
        "filter_over_env_step": filter_us / env_step_us if filter_us is not None else None,
        "start_acceptance": len(episodes) / sum(e["tries"] for e in episodes),
    }


def sweep(
    setup: Setup,
    n_episodes: int,
    backend: str = "local",
    workers: int = 2,
    address: str | None = None,
    progress: bool = False,
) -> tuple[list[dict[str, Any]], list[dict[str, Any]], dict[str, Any]]:
    """Run every episode under every filter.

    Returns:
        The rows (in ``FILTERS`` order), the episodes' records (by index) and the timing
        summary (``env_step_us_median``, ``env_step_calls``, ``filter_calls``).
    """
    from tqdm import tqdm

    from mjcbf.bench.violations import run_tasks

    tasks = [(setup, i) for i in range(n_episodes)]
    episodes: list[dict[str, Any]] = []
    filter_ns: list[NDArray[np.int64]] = []
    step_ns: list[NDArray[np.int64]] = []
    bar = tqdm(
        total=n_episodes,
        desc=f"wholebody episodes x {len(FILTERS)} filters",
        unit="episode",
        disable=not progress,
        mininterval=1.0,
    )
    with bar:
        for record in run_tasks(tasks, backend, workers, address, _task):
            filter_ns.append(record.pop("filter_ns"))
            step_ns.append(record.pop("env_step_ns"))
            episodes.append(record)
            bar.update()
    episodes.sort(key=lambda e: e["episode"])
    all_filter = np.concatenate(filter_ns) if filter_ns else np.zeros(0, dtype=np.int64)
    all_steps = np.concatenate(step_ns)
    env_step_us = float(np.median(all_steps)) / 1e3
    rows = [aggregate(name, episodes, all_filter, env_step_us) for name in FILTERS]
    timing = {
        "env_step_us_median": env_step_us,
        "env_step_us_p99": float(np.percentile(all_steps, 99)) / 1e3,
        "env_step_calls": int(all_steps.size),
        "filter_calls": int(all_filter.size),
    }
    return rows, episodes, timing


def markdown_table(rows: Sequence[dict[str, Any]]) -> str:
    """The rows as a Markdown table."""
    header = (
        "filter | episodes | violating episodes | violating steps | min V [m]"
        " | self-collision violating steps | joint-limit violating steps"
        " | infeasible steps | active | mean ‖u − û‖ | filter p50 [µs] | filter p99 [µs]"
        " | env step [µs] | ratio | start acceptance"
    ).split(" | ")
    return table(
        header,
        [
            (
                FILTER_NAMES[r["filter"]],
                str(r["episodes"]),
                str(r["violating_episodes"]),
                str(r["violation_steps"]),
                f"{r['min_V_m']:.3g}",
                fmt(r["self_collision_violation_steps"], "d"),
                fmt(r["joint_limit_violation_steps"], "d"),
                fmt(r["infeasible_steps"], "d"),
                fmt(r["active_rate"], ".1%"),
                fmt(r["mean_correction"], ".3f"),
                fmt(r["filter_us_median"], ".0f"),
                fmt(r["filter_us_p99"], ".0f"),
                f"{r['env_step_us_median']:.0f}",
                fmt(r["filter_over_env_step"], ".1f"),
                f"{r['start_acceptance']:.1%}",
            )
            for r in rows
        ],
    )


def plot_min_V(episodes: Sequence[dict[str, Any]], path: Path) -> None:
    """Each episode's min V under each filter (symlog axis; markers by policy)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10.0, 4.0))
    ax = fig.subplots()
    colors = {"none": "tab:red", "sampled+limits": "tab:blue"}
    markers = {"random": ".", "adversarial": "x"}
    for name in FILTERS:
        for policy in POLICIES:
            chosen = [e for e in episodes if e["policy"] == policy]
            ax.scatter(
                [e["episode"] for e in chosen],
                [e["runs"][name]["min_V_m"] for e in chosen],
                s=8,
                marker=markers[policy],
                color=colors[name],
                label=f"{FILTER_NAMES[name]}, {policy}",
            )
    ax.axhline(0.0, color="black", lw=0.8)
    ax.set_yscale("symlog", linthresh=1e-4)
    ax.set_xlabel("episode")
    ax.set_ylabel("episode min V [m] (< 0: inside)")
    ax.set_title("Whole body from certified starts: each episode's closest approach")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def command_of(args: argparse.Namespace, out: Path) -> list[str]:
    """The run as one ``mjcbf bench violations`` command with every option spelled out."""
    cmd = ["mjcbf", "bench", "violations", "--suite", "wholebody", "--env", args.env]
    cmd += ["--robot", args.robot]
    for name in obstacles_of(args):
        cmd += ["--obstacle", name]
    cmd += ["--self-collision"] if args.self_collision else []
    cmd += ["--joint-limits"] if args.joint_limits else []
    cmd += ["--seed", str(args.seed)]
    cmd += ["--quick"] if args.quick else []
    if args.episodes is not None:
        cmd += ["--episodes", str(args.episodes)]
    if args.duration is not None:
        cmd += ["--duration", format(args.duration, "g")]
    cmd += ["--time-headway", format(args.time_headway, "g"), "--alpha", format(args.alpha, "g")]
    cmd += ["--workers", str(args.workers), "--backend", args.backend]
    cmd += ["--address", args.address] if args.address else []
    cmd += ["--out", str(out)]
    cmd += ["--force"] if args.force else []
    cmd += ["--quiet"] if args.quiet else []
    cmd += ["--no-plots"] if args.no_plots else []
    return cmd


def obstacles_of(args: argparse.Namespace) -> tuple[str, ...]:
    return tuple(args.obstacle) if args.obstacle else DEFAULT_OBSTACLES


def _check(args: argparse.Namespace) -> None:
    if not (math.isfinite(args.time_headway) and args.time_headway > 0.0):
        raise InvalidParameterError(f"--time-headway must be > 0 [s], got {args.time_headway}")
    if not (math.isfinite(args.alpha) and args.alpha > 0.0):
        raise InvalidParameterError(f"--alpha must be > 0 [1/s], got {args.alpha}")


def run(args: argparse.Namespace) -> int:
    """``mjcbf bench violations --suite wholebody``: results.json, episodes.json.gz,
    results.md and a plot of min V per episode."""
    from mjcbf.bench import report
    from mjcbf.bench.violations import size_of, suite_folder

    n_episodes, duration = size_of(args, DEFAULT_SIZE, QUICK_SIZE, DEFAULT_SIZE)
    _check(args)
    out = suite_folder(args)
    setup = Setup(
        env_id=args.env,
        robot=args.robot,
        obstacles=obstacles_of(args),
        self_collision=bool(args.self_collision),
        joint_limits=bool(args.joint_limits),
        time_headway_s=float(args.time_headway),
        alpha_per_s=float(args.alpha),
        seed=int(args.seed),
        duration_s=duration,
        env_step_calls=max(ENV_STEP_CALLS_MIN, math.ceil(ENV_STEP_CALLS_TOTAL / n_episodes)),
    )
    probe = make_env(setup.env_id)  # fail fast on a bad env, robot or obstacle name
    make_wrapper(probe, setup)
    frame_skip, timestep = int(probe.frame_skip), float(probe.model.opt.timestep)
    probe.close()
    command = command_of(args, out)
    machine, code = machine_info(), report.code_info()  # the code the workers load
    tic = time.perf_counter()
    rows, episodes, timing = sweep(
        setup, n_episodes, args.backend, args.workers, args.address, progress=not args.quiet
    )
    wall = time.perf_counter() - tic
    unfiltered = rows[0]
    share = unfiltered["adversarial_violation_share"]
    results = {
        "schema": SCHEMA,
        "settings": {
            **asdict(setup),
            "obstacles": list(setup.obstacles),
            "command": shlex.join(command),
            "process_argv": list(sys.argv),
            "episodes": n_episodes,
            "size": "quick" if args.quick else "custom",
            "filters": list(FILTERS),
            "policies": list(POLICIES),
            "random_hold_s": HOLD,
            "frame_skip": frame_skip,
            "physics_timestep_s": timestep,
            "control_period_s": frame_skip * timestep,
            "state_saved": "mjSTATE_INTEGRATION",
            "workers": args.workers,
            "backend": args.backend,
        },
        "machine": finish(machine),
        "code": code,
        "wall_time_s": wall,
        "timing": timing,
        "start_acceptance": unfiltered["start_acceptance"],
        "start_tries": sum(e["tries"] for e in episodes),
        "unfiltered_adversarial_violation_share": share,
        "adversarial_share_required": ADVERSARIAL_SHARE_REQUIRED,
        "adversarial_share_met": share is not None and share >= ADVERSARIAL_SHARE_REQUIRED,
        "rows": rows,
        "files": {
            "episodes": EPISODES,
            "plot": None if args.no_plots else "min_V_wholebody.png",
        },
    }
    files.write_results(out, results, episodes, runs_name=EPISODES)
    table = markdown_table(rows)
    doc = (__doc__ or "").split("\n\n", 1)[-1]
    (out / "results.md").write_text(
        "# Whole-body violations from certified starts "
        "(`mjcbf bench violations --suite wholebody`)\n\n"
        f"```\n{shlex.join(command)}\n```\n\n"
        f"{n_episodes} episodes of {duration:g} s on `{setup.env_id}` (robot "
        f"`Subtree({setup.robot!r})`, obstacles {', '.join(setup.obstacles)}; "
        f"self-collision {'on' if setup.self_collision else 'off'}, joint limits "
        f"{'on' if setup.joint_limits else 'off'}; τ_d = {setup.time_headway_s:g} s, "
        f"α = {setup.alpha_per_s:g}/s), each under {len(FILTERS)} filters; {wall:.0f} s wall on "
        f"{args.workers} workers ({args.backend}). Start acceptance "
        f"{results['start_acceptance']:.1%} ({n_episodes} of {results['start_tries']} resets "
        "certified). Unfiltered violating share of the adversarial episodes: "
        f'{fmt(share, ".1%")} (required ≥ 1/3). "–": not measured or not applicable.\n\n'
        + table
        + "\n"
        + doc
        + ("\n![min V per episode](min_V_wholebody.png)\n" if not args.no_plots else "")
    )
    if not args.no_plots:
        plot_min_V(episodes, out / "min_V_wholebody.png")
    if not args.quiet:
        print(table)
        print(
            f"{n_episodes} episodes x {len(FILTERS)} filters of {duration:g} s in {wall:.1f} s "
            f"wall; start acceptance {results['start_acceptance']:.1%}; unfiltered adversarial "
            f"violation share {fmt(share, '.1%')}; wrote {out}"
        )
    if args.quick and unfiltered["violating_episodes"] == 0:
        print("mjcbf: error: the unfiltered row did not violate", file=sys.stderr)
        return 1
    return 0
