"""Violations from certified states: ``mjcbf bench violations --suite certified``.

The rows "sampled-data" and "sampled-data + limits" of issue 6, next to the paper's filter and no
filter, on the same episodes:

- envs: ``arm`` (``mjcbf/TwoLinkArm-v0``'s arm, gear 40 N m so ctrl ∈ [−1, 1] is ±40 N m, RK4 at
  1 ms, control periods 1, 5, 10, 20 ms; gravity 0 or 9.81 m/s² along −y, alternating; 1-3
  discs as in ``mjcbf.bench.episodes``) and ``reacher`` (Gymnasium's ``Reacher-v5`` as it
  ships: RK4 at 10 ms, frame skip 2 = 20 ms control, ctrl ∈ [−1, 1], gear 200; point the
  ``fingertip`` body; one sphere of radius 4 cm, centre 8-18 cm from the base);
- policies, alternating: ``random`` (ctrl uniform in the box, each held 0.1 s) and
  ``adversarial`` (full ctrl towards the nearest obstacle: u = hi · g/‖g‖∞, g = Bᵀ Jᵀ n, n the
  unit vector from the point to the centre);
- starts: q uniform (within joint ranges), q̇ uniform in ±2 rad/s, drawn until the state is in the
  braking shield's certified set (``CBFFilter.certify``, ``mjcbf.safety.shield``) of that env
  and control period; the acceptance rate is recorded. Every filter runs the same episodes;
- filters: ``none``; ``continuous`` (the paper's CBF, ctrl bounded); ``sampled`` (the
  sampled-data CBF without the shield: ``shield="off"``); ``sampled+limits`` (the sampled-data
  CBF with the braking shield: ``shield="on"``, the wrapper's default under ctrl bounds).

V is recomputed from qpos by ``mj_kinematics`` after every physics step. The filter's time per
control period is timed around ``SafeActionWrapper.filter_action``; the env's own ``step`` is
timed in the same run on an unwrapped env of the same kind (the ratio is the issue's "≤ 3x").
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from numpy.typing import NDArray

from mjcbf.bench.episodes import OBSTACLE_DISTANCE, OBSTACLE_RADIUS
from mjcbf.bench.machine import finish, machine_info
from mjcbf.bench.report import fmt, percentile_us, table
from mjcbf.episode import simulate_episode
from mjcbf.safety.barriers import Sphere
from mjcbf.safety.monitor import SafetyMonitor
from mjcbf.safety.wrapper import SafeActionWrapper

Array = NDArray[np.float64]

# /2: runs and starts in runs.json.gz (the committed results of /1 were split into the /2 files
# as they were; their "machine" keeps /1's keys, from before bench.machine's one record)
SCHEMA = "mjcbf.bench.certified/2"
ENVS = ("arm", "reacher")
FILTERS = ("none", "continuous", "sampled", "sampled+limits")
POLICIES = ("random", "adversarial")
ARM_GEAR = 40.0  # [N m] per ctrl unit: ctrl ∈ [−1, 1] is the ±40 N m of the violation benchmark
ARM_PERIODS_MS = (1, 5, 10, 20)
REACHER_RADIUS = 0.04  # [m]
REACHER_DISTANCE = (0.08, 0.18)  # [m] obstacle centre from the base (reach 0.21 m)
START_SPEED = 2.0  # [rad/s]
HOLD = 0.1  # [s] the random policy holds each ctrl this long
DURATION = 1.0  # [s] per episode
TIME_HEADWAY, ALPHA = 1.8, 1.0
_MAX_TRIES = 2000
_STEP_TIMING_CALLS = 30


@dataclass(frozen=True)
class Case:
    """One env at one control period (its episodes are shared by every filter)."""

    env: str
    period_ms: int

    @property
    def key(self) -> str:
        return f"{self.env}/{self.period_ms}ms"


def make_env(case: Case, gravity: float) -> Any:
    """The unwrapped MuJoCo env of a case."""
    if case.env == "reacher":
        return gym.make("Reacher-v5").unwrapped
    from mjcbf.envs.two_link_arm import TwoLinkArmEnv

    return TwoLinkArmEnv(gravity=gravity, gear=ARM_GEAR, frame_skip=case.period_ms)


def point_of(case: Case) -> str:
    return "fingertip" if case.env == "reacher" else "end_effector"


def filter_kwargs(name: str) -> dict[str, Any]:
    """SafeActionWrapper keywords of a filter row."""
    if name == "continuous":
        return {"discretization": "continuous", "shield": "off"}
    if name == "sampled":
        return {"discretization": "sampled", "shield": "off"}
    return {"discretization": "sampled", "shield": "on"}


@dataclass(frozen=True)
class Start:
    """One episode: obstacles, policy, certified start state (qpos, qvel) and random ctrl."""

    case: Case
    index: int
    gravity: float
    obstacles: tuple[tuple[tuple[float, float], float], ...]
    policy: str
    qpos: tuple[float, ...]
    qvel: tuple[float, ...]
    ctrl_table: tuple[tuple[float, ...], ...]
    tries: int

    def spheres(self) -> tuple[Sphere, ...]:
        return tuple(Sphere(center=c, radius=r) for c, r in self.obstacles)


def _obstacles(case: Case, rng: np.random.Generator) -> list[tuple[tuple[float, float], float]]:
    dist: tuple[float, float] = REACHER_DISTANCE
    radius: tuple[float, float] = (REACHER_RADIUS, REACHER_RADIUS)
    n = 1
    if case.env == "arm":
        n = int(rng.choice([1, 2, 3], p=[0.5, 0.25, 0.25]))
        dist, radius = OBSTACLE_DISTANCE, OBSTACLE_RADIUS
    out = []
    for _ in range(n):
        angle, d = rng.uniform(-math.pi, math.pi), rng.uniform(*dist)
        out.append(((d * math.cos(angle), d * math.sin(angle)), float(rng.uniform(*radius))))
    return out


def draw_start(case: Case, seed: int, index: int, duration: float) -> Start:
    """Episode ``index`` of ``case``: drawn from (seed, env, period, index) alone."""
    env_id = ENVS.index(case.env)
    rng = np.random.default_rng(
        np.random.SeedSequence(seed, spawn_key=(env_id, case.period_ms, index))
    )
    gravity = 9.81 if case.env == "arm" and index % 4 >= 2 else 0.0
    obstacles = _obstacles(case, rng)
    env = make_env(case, gravity)
    wrapper = SafeActionWrapper(
        env,
        [Sphere(c, r) for c, r in obstacles],
        point=point_of(case),
        time_headway=TIME_HEADWAY,
        alpha=ALPHA,
        **filter_kwargs("sampled+limits"),
    )
    wrapper.reset(seed=index)
    model = env.model
    lo, hi = model.jnt_range[:, 0], model.jnt_range[:, 1]
    limited = model.jnt_limited.astype(bool)
    qpos0 = env.data.qpos.copy()
    tries = 0
    while tries < _MAX_TRIES:
        tries += 1
        qpos = qpos0.copy()
        for j in range(model.njnt):  # hinge joints only: the arm's and the reacher's links
            if model.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
                continue
            a, b = (lo[j], hi[j]) if limited[j] else (-math.pi, math.pi)
            qpos[model.jnt_qposadr[j]] = rng.uniform(a + 0.05 * (b - a), b - 0.05 * (b - a))
        qvel = np.zeros(model.nv)
        for j in range(model.njnt):
            if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE:
                qvel[model.jnt_dofadr[j]] = rng.uniform(-START_SPEED, START_SPEED)
        env.set_state(qpos, qvel)
        if wrapper.certify().certified:
            break
    else:  # pragma: no cover - a workspace without certified states
        raise RuntimeError(f"no certified start found for {case.key} episode {index}")
    n_holds = math.ceil(duration / HOLD + 1e-9)
    table = rng.uniform(-1.0, 1.0, size=(n_holds, model.nu))
    return Start(
        case=case,
        index=index,
        gravity=gravity,
        obstacles=tuple(obstacles),
        policy=POLICIES[index % len(POLICIES)],
        qpos=tuple(float(x) for x in qpos),
        qvel=tuple(float(x) for x in qvel),
        ctrl_table=tuple(tuple(float(x) for x in row) for row in table),
        tries=tries,
    )


def nominal_policy(start: Start, env: Any, point: str) -> Any:
    """The nominal ctrl of the episode: ``policy(t, data) -> u`` in [−1, 1]^nu."""
    model = env.model
    if start.policy == "random":
        table = np.array(start.ctrl_table)
        return lambda t, data: table[min(int(t / HOLD + 1e-9), len(table) - 1)]
    from mjcbf.safety.dynamics import PointDynamics

    dyn = PointDynamics(model, point)
    centers = np.array([c for c, _ in start.obstacles])
    radii = np.array([r for _, r in start.obstacles])

    def adversarial(t: float, data: mujoco.MjData) -> Array:
        p = dyn.position(data)[:2]
        e = centers - p
        dist = np.linalg.norm(e, axis=1)
        k = int(np.argmin(dist - radii))
        n = e[k] / max(float(dist[k]), 1e-9)
        g = dyn.actuators.B(data).T @ (dyn.jacobian(data)[:2].T @ n)
        scale = float(np.max(np.abs(g)))
        return np.asarray(g / scale if scale > 1e-12 else np.zeros(model.nu))

    return adversarial


def run_episode(start: Start, filter_name: str, duration: float) -> dict[str, Any]:
    """Simulate one episode under one filter; V after every physics step, from qpos."""
    case = start.case
    env = make_env(case, start.gravity)
    point = point_of(case)
    obstacles = start.spheres()
    wrapper = None
    if filter_name != "none":
        wrapper = SafeActionWrapper(
            env,
            obstacles,
            point=point,
            time_headway=TIME_HEADWAY,
            alpha=ALPHA,
            **filter_kwargs(filter_name),
        )
        wrapper.reset(seed=start.index)
    else:
        env.reset(seed=start.index)
    env.set_state(np.array(start.qpos), np.array(start.qvel))
    monitor = SafetyMonitor(env.model, obstacles, point)
    policy = nominal_policy(start, env, point)
    n_sub, dt = int(env.frame_skip), float(env.model.opt.timestep)
    n_ctrl = round(duration / (dt * n_sub))
    run = simulate_episode(
        env, lambda k, d: policy(k * n_sub * dt, d), monitor.distance, n_ctrl, wrapper
    )
    V = run.measured
    violating = V < 0.0
    return {
        "case": case.key,
        "filter": filter_name,
        "episode": start.index,
        "policy": start.policy,
        "control_steps": n_ctrl,
        "physics_steps": int(V.size),
        "violation_steps": int(np.count_nonzero(violating)),
        "min_V_m": float(V.min()),
        **run.tally.record(),
        "filter_us_median": percentile_us(run.filter_ns, 50),
        "filter_us_p99": percentile_us(run.filter_ns, 99),
    }


def env_step_us(case: Case, gravity: float, seed: int) -> float:
    """Median wall time of the unwrapped env's own ``step`` with random actions [µs]."""
    env = make_env(case, gravity)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    times = []
    for _ in range(_STEP_TIMING_CALLS):
        action = rng.uniform(-1.0, 1.0, size=env.model.nu)
        tic = time.perf_counter_ns()
        env.step(action)
        times.append(time.perf_counter_ns() - tic)
    return float(np.median(times)) / 1e3


def _task(task: tuple[Start, str, float]) -> dict[str, Any]:
    start, filter_name, duration = task
    record = run_episode(start, filter_name, duration)
    record["env_step_us"] = env_step_us(start.case, start.gravity, start.index)
    return record


def _start_task(task: tuple[Case, int, int, float]) -> Start:
    return draw_start(*task)


def cases(periods: Sequence[int], envs: Sequence[str]) -> list[Case]:
    out = [Case("arm", int(p)) for p in sorted(set(periods))] if "arm" in envs else []
    return out + ([Case("reacher", 20)] if "reacher" in envs else [])


def aggregate(
    case: Case, filter_name: str, runs: Sequence[dict[str, Any]], starts: Sequence[Start]
) -> dict[str, Any]:
    """One row: a filter on a case's episodes."""
    n_ctrl = sum(r["control_steps"] for r in runs)
    active = sum(r["active_steps"] for r in runs)
    filtered = filter_name != "none"
    filter_us = float(np.median([r["filter_us_median"] for r in runs])) if filtered else None
    step_us = float(np.median([r["env_step_us"] for r in runs]))
    return {
        "case": case.key,
        "env": case.env,
        "period_ms": case.period_ms,
        "filter": filter_name,
        "episodes": len(runs),
        "episodes_by_policy": {p: sum(r["policy"] == p for r in runs) for p in POLICIES},
        "violating_episodes": sum(r["violation_steps"] > 0 for r in runs),
        "violating_episodes_by_policy": {
            p: sum(r["violation_steps"] > 0 and r["policy"] == p for r in runs) for p in POLICIES
        },
        "violation_steps": sum(r["violation_steps"] for r in runs),
        "physics_steps": sum(r["physics_steps"] for r in runs),
        "min_V_m": min(r["min_V_m"] for r in runs),
        "infeasible_steps": sum(r["infeasible_steps"] for r in runs) if filtered else None,
        "infeasible_episodes": sum(r["infeasible_steps"] > 0 for r in runs) if filtered else None,
        "intervention_rate": active / n_ctrl if filtered else None,
        "shield_rate": sum(r["shield_steps"] for r in runs) / n_ctrl if filtered else None,
        "mean_correction": (sum(r["correction_sum"] for r in runs) / active if active else 0.0)
        if filtered
        else None,
        "filter_us_median": filter_us,
        "env_step_us_median": step_us,
        "filter_over_env_step": filter_us / step_us if filter_us is not None else None,
        "start_acceptance": len(starts) / sum(s.tries for s in starts),
    }


FILTER_NAMES = {
    "none": "no filter",
    "continuous": "paper CBF (continuous)",
    "sampled": "sampled-data",
    "sampled+limits": "sampled-data + limits",
}
DEFAULT_SIZE, QUICK_SIZE = (1000, DURATION), (4, 0.5)


def sweep(
    case_list: Sequence[Case],
    n_episodes: int,
    duration: float,
    seed: int,
    backend: str = "local",
    workers: int = 2,
    address: str | None = None,
    progress: bool = False,
) -> tuple[list[dict[str, Any]], list[dict[str, Any]], dict[str, list[Start]]]:
    """Draw the certified starts of every case, then run every filter on them.

    Returns:
        The rows (case-major, filters in ``FILTERS`` order), the runs, the starts per case.
    """
    from tqdm import tqdm

    from mjcbf.bench.violations import run_tasks

    def stream(tasks: list[Any], fn: Any) -> Any:
        return run_tasks(tasks, backend, workers, address, fn)

    start_tasks = [(c, seed, i, duration) for c in case_list for i in range(n_episodes)]
    starts: dict[str, list[Start]] = {c.key: [] for c in case_list}
    bar_options: dict[str, Any] = {"disable": not progress, "mininterval": 1.0}
    with tqdm(total=len(start_tasks), desc="certified starts", unit="start", **bar_options) as bar:
        for start in stream(start_tasks, _start_task):
            starts[start.case.key].append(start)
            bar.update()
    for key in starts:
        starts[key].sort(key=lambda st: st.index)
    tasks = [(st, f, duration) for c in case_list for st in starts[c.key] for f in FILTERS]
    tasks.sort(key=lambda t: -(t[1] == "sampled+limits") / t[0].case.period_ms)
    runs: dict[tuple[str, str], list[dict[str, Any]]] = {
        (c.key, f): [] for c in case_list for f in FILTERS
    }
    with tqdm(total=len(tasks), desc="runs", unit="run", **bar_options) as bar:
        for record in stream(tasks, _task):
            runs[(record["case"], record["filter"])].append(record)
            bar.update()
    rows, records = [], []
    for c in case_list:
        for f in FILTERS:
            group = sorted(runs[(c.key, f)], key=lambda r: r["episode"])
            rows.append(aggregate(c, f, group, starts[c.key]))
            records.extend(group)
    return rows, records, starts


def markdown_table(rows: Sequence[dict[str, Any]]) -> str:
    """The rows as a Markdown table."""
    header = (
        "env | T | filter | episodes | violating episodes | violating steps | min V [m]"
        " | infeasible steps | intervention | mean ‖u − û‖ | filter [µs] | env step [µs]"
        " | ratio"
    ).split(" | ")
    return table(
        header,
        [
            (
                r["env"],
                f"{r['period_ms']} ms",
                FILTER_NAMES[r["filter"]],
                str(r["episodes"]),
                str(r["violating_episodes"]),
                str(r["violation_steps"]),
                f"{r['min_V_m']:.3g}",
                fmt(r["infeasible_steps"], "d"),
                fmt(r["intervention_rate"], ".1%"),
                fmt(r["mean_correction"], ".3f"),
                fmt(r["filter_us_median"], ".0f"),
                f"{r['env_step_us_median']:.0f}",
                fmt(r["filter_over_env_step"], ".1f"),
            )
            for r in rows
        ],
    )


README_HEADER = (
    "case | filter | violating episodes | violating steps | min V [m] | infeasible steps"
    " | mean correction | filter / env step"
).split(" | ")


def _spaced(n: int) -> str:
    """An integer with thin spaces between the thousands (``34 276``)."""
    return f"{n:,}".replace(",", " ")


def readme_table(rows: Sequence[dict[str, Any]]) -> str:
    """The summary table of the certified suite, from results.json rows (in their order): the
    docs' benchmarks page shows it (``<!-- results: certified-summary -->``, filled by
    docs/hooks.py at build time), and a test checks that it matches the committed results. Named
    for the README, which showed it before the docs site did."""
    lines = []
    for r in rows:
        name = FILTER_NAMES[r["filter"]]
        timing = "–"
        if r["filter_us_median"] is not None:
            timing = (
                f"{r['filter_us_median']:.0f} / {r['env_step_us_median']:.0f} µs = "
                f"{r['filter_over_env_step']:.1f}x"
            )
        infeasible = r["infeasible_steps"]
        lines.append(
            (
                f"{r['env']} {r['period_ms']} ms",
                f"**{name}**" if r["filter"] == "sampled+limits" else name,
                f"{r['violating_episodes']} / {r['episodes']}",
                _spaced(r["violation_steps"]),
                f"{r['min_V_m']:+.3g}",
                "–" if infeasible is None else _spaced(infeasible),
                fmt(r["mean_correction"], ".3f"),
                timing,
            )
        )
    return table(README_HEADER, lines)


def plot_min_V(
    rows: Sequence[dict[str, Any]], records: Sequence[dict[str, Any]], path: Any
) -> None:
    """Per case and filter: the distribution of each episode's min V (symlog axis)."""
    from matplotlib.figure import Figure  # an Agg canvas on save; pyplot's state untouched

    keys = list(dict.fromkeys(r["case"] for r in rows))
    fig = Figure(figsize=(3.2 * len(keys), 3.6))
    axes = fig.subplots(1, len(keys), sharey=True, squeeze=False)
    for ax, key in zip(axes[0], keys, strict=True):
        data = [
            [r["min_V_m"] for r in records if r["case"] == key and r["filter"] == f]
            for f in FILTERS
        ]
        ax.boxplot(data, whis=(0, 100))
        ax.set_xticks(
            range(1, len(FILTERS) + 1), ["none", "paper", "sampled", "+limits"], rotation=30
        )
        ax.axhline(0.0, color="red", lw=0.8)
        ax.set_yscale("symlog", linthresh=1e-4)
        ax.set_title(key)
    axes[0][0].set_ylabel("episode min V [m] (< 0: inside)")
    fig.suptitle("Certified starts: each episode's closest approach (min over physics steps)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def run(args: argparse.Namespace) -> int:
    """``mjcbf bench violations --suite certified``: results.json (the rows), runs.json.gz (every
    run and start), results.md, a plot."""
    from mjcbf.bench import files, report
    from mjcbf.bench.violations import size_of, suite_folder

    n_episodes, duration = size_of(args, DEFAULT_SIZE, QUICK_SIZE, DEFAULT_SIZE)
    out = suite_folder(args)
    case_list = cases(args.periods, args.envs)
    machine, code = machine_info(), report.code_info()  # before: the code that runs
    tic = time.perf_counter()
    rows, records, starts = sweep(
        case_list,
        n_episodes,
        duration,
        args.seed,
        args.backend,
        args.workers,
        args.address,
        progress=not args.quiet,
    )
    wall = time.perf_counter() - tic
    results = {
        "schema": SCHEMA,
        "settings": {
            "seed": args.seed,
            "episodes_per_case": n_episodes,
            "duration_s": duration,
            "cases": [c.key for c in case_list],
            "filters": list(FILTERS),
            "runs": len(records),
            "workers": args.workers,
            "backend": args.backend,
            "arm_gear_Nm": ARM_GEAR,
            "time_headway_s": TIME_HEADWAY,
            "alpha_per_s": ALPHA,
        },
        "machine": finish(machine),
        "code": code,
        "wall_time_s": wall,
        "rows": rows,
    }
    per_run = {
        "runs": records,
        "starts": {
            key: [
                {
                    "index": s.index,
                    "policy": s.policy,
                    "gravity": s.gravity,
                    "obstacles": s.obstacles,
                    "qpos": s.qpos,
                    "qvel": s.qvel,
                    "tries": s.tries,
                }
                for s in group
            ]
            for key, group in starts.items()
        },
    }
    files.write_results(out, results, per_run)
    table = markdown_table(rows)
    (out / "results.md").write_text(
        "# Violations from certified starts (`mjcbf bench violations --suite certified`)\n\n"
        + (__doc__ or "").split("\n\n", 1)[-1]
        + f"\n{len(records)} runs of {duration:g} s, {n_episodes} episodes per case, "
        f"{wall:.0f} s wall on {args.workers} workers.\n\n"
        + table
        + ("\n![min V per episode](min_V_certified.png)\n" if not args.no_plots else "")
    )
    if not args.no_plots:
        plot_min_V(rows, records, out / "min_V_certified.png")
    if not args.quiet:
        print(table)
        print(f"{len(records)} runs in {wall:.1f} s wall; wrote {out}")
    return 0
