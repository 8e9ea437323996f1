"""Constraint violations of each filter configuration on the same random episodes.

Every configuration runs every episode of ``mjcbf.bench.episodes`` (drawn from ``--seed``) for the
same simulated time. V, the distance of the tip to the nearest obstacle surface [m], is recomputed
from qpos by MuJoCo's forward kinematics after every 1 ms physics step, never taken from the
filter. The ctrl is held (ZOH) over the physics steps of a control period.

Configurations (rows), each at every control period of ``--periods`` (1, 5, 10, 20 ms):

- ``none``: no filter (the nominal torque stays within ±τ_nom, so the limit does not matter);
- ``continuous``: the paper's CBF as built, ``SafeActionWrapper(discretization="continuous")``:
  dh̃/dt + α(h̃) ≥ 0 at the sample (Eq. 15), α(h̃) = h̃ [1/s], τ_d = 1.8 s;
- ``sampled``: the sampled-data CBF (``discretization="sampled"``) without the braking shield
  (``shield="off"``; the shield and its certified starts are ``--suite certified``);
- each filter ``torque-limited`` (actuators saturate at ±τ_nom = 40 N m, the nominal policies'
  range, and the QP has those bounds) or ``unlimited`` (actuators saturate at ±800 N m, 20 x
  the nominal's range; ``saturated_steps`` in results.json counts the control steps at it).

Runs, (episode, configuration) pairs, are independent and deterministic: the results do not depend
on ``--workers`` or ``--backend`` (only the wall-clock fields do: filter times, CPU seconds).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import mujoco
import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from mjcbf.bench.episodes import NOMINAL_TORQUE, TIME_HEADWAY, Episode, make_policy, sample_episodes
from mjcbf.bench.machine import finish, machine_info
from mjcbf.bench.options import add_output_options, add_quiet, nonnegative_int, output_folder
from mjcbf.episode import simulate_episode
from mjcbf.errors import InvalidParameterError, MjcbfError

if TYPE_CHECKING:
    from mjcbf.safety.filter import FilterResult

Array = NDArray[np.float64]

SCHEMA = "mjcbf.bench.violations/1"
# --suite wholebody's defaults (None on the command line: given or not is how the suite is chosen)
WHOLEBODY_DEFAULTS = {"env": "mjcbf/Arm7-v0", "robot": "link1", "time_headway": 0.2, "alpha": 10.0}
_WHOLEBODY_FLAGS = ("obstacle", "self_collision", "joint_limits")
PERIODS_MS = (1, 5, 10, 20)  # control periods [ms] (the physics step is 1 ms)
FILTERS = ("none", "continuous", "sampled")
UNLIMITED_TORQUE = 20.0 * NOMINAL_TORQUE  # [N m] actuator range "without torque limits"
ALPHA = 1.0  # γ of α(h̃) = γ h̃ [1/s]
DURATION = 10.0  # [s] per episode
DEFAULT_EPISODES = 24  # x 20 configurations = 480 runs of 10 s: sized for 5 minutes on 2 cores
FULL_EPISODES = 50  # x 20 configurations = 1000 runs of 10 s
QUICK_EPISODES, QUICK_DURATION = 3, 2.0
TIME_BINS_US = np.logspace(-1.0, 7.0, 801)  # [µs] edges of the filter-time histogram (2.3 % wide)
_SATURATION = 1.0 - 1e-9  # |ctrl| at or beyond this is at the actuator's limit


@dataclass(frozen=True)
class Configuration:
    """One row of the benchmark.

    Attributes:
        filter: "none", "continuous" (the paper's CBF) or "sampled" (sampled-data CBF).
        torque_limited: Actuators saturate at ±τ_nom and the QP has those bounds; else ±20 τ_nom.
        period_ms: Control period [ms]: the ctrl is held for this many 1 ms physics steps.
    """

    filter: str
    torque_limited: bool
    period_ms: int

    @property
    def torque_limit(self) -> float:
        """The actuators' range |τ| ≤ gear [N m] (ctrl ∈ [−1, 1], torque = gear x ctrl)."""
        return NOMINAL_TORQUE if self.torque_limited else UNLIMITED_TORQUE

    @property
    def family(self) -> str:
        """The configuration without its period, e.g. "sampled-data CBF, torque-limited"."""
        if self.filter == "none":
            return "no filter"
        name = "paper CBF (continuous)" if self.filter == "continuous" else "sampled-data CBF"
        return f"{name}, {'torque-limited' if self.torque_limited else 'unlimited'}"

    @property
    def key(self) -> str:
        """A unique id, e.g. "sampled/limited/5ms" or "none/5ms"."""
        if self.filter == "none":
            return f"none/{self.period_ms}ms"
        limit = "limited" if self.torque_limited else "unlimited"
        return f"{self.filter}/{limit}/{self.period_ms}ms"

    def as_dict(self) -> dict[str, Any]:
        """The configuration as JSON-ready values."""
        return {
            "key": self.key,
            "family": self.family,
            "filter": self.filter,
            "torque_limited": self.torque_limited,
            "torque_limit_Nm": self.torque_limit,
            "period_ms": self.period_ms,
        }


def configurations(periods: Sequence[int], filters: Sequence[str] = FILTERS) -> list[Configuration]:
    """The grid, family by family: no filter (torque-limited, where the limit is never reached),
    then each filter unlimited and torque-limited, each at every period."""
    out: list[Configuration] = []
    for f in FILTERS:
        if f not in filters:
            continue
        for limited in (True,) if f == "none" else (False, True):
            out.extend(Configuration(f, limited, int(p)) for p in sorted(set(periods)))
    return out


class Trace(NamedTuple):
    """One simulated run.

    Attributes:
        V: min over obstacles of V after each physics step [m]. Shape (n_physics,).
        u_nominal: Nominal ctrl of each control step. Shape (n_control, nu).
        u: Applied ctrl. Shape (n_control, nu).
        qpos: qpos at the end of each control period [rad]. Shape (n_control, nq).
        active, feasible, failed: Filter flags per control step (active False, feasible True
            and failed False without a filter). Shape (n_control,).
        correction: ‖u − û‖ per control step [ctrl units]. Shape (n_control,).
        h: The filter's min over obstacles of h̃ = V + τ_d V̇ (Eq. 8) at each sample [m]
            (NaN without a filter). Shape (n_control,).
        filter_ns: Wall time of each ``SafeActionWrapper.filter_action`` call [ns].
            Shape (n_control,), (0,) without a filter.
        cpu_s: CPU time of the whole run [s].
    """

    V: Array
    u_nominal: Array
    u: Array
    qpos: Array
    active: NDArray[np.bool_]
    feasible: NDArray[np.bool_]
    failed: NDArray[np.bool_]
    correction: Array
    h: Array
    filter_ns: NDArray[np.int64]
    cpu_s: float


def simulate(episode: Episode, config: Configuration) -> Trace:
    """Simulate ``episode`` under ``config``.

    Per control period (``mjcbf.episode.simulate_episode``): ``mj_forward``; the nominal torque
    τ̂ (``make_policy``) as ctrl û = τ̂ / gear; the filtered ctrl u =
    ``SafeActionWrapper.filter_action(û)`` (timed; it clips û to the action space, runs its own
    ``mj_forward`` and filters); then ``data.ctrl = u`` and ``period_ms`` single ``mj_step``
    calls, each followed by ``mj_kinematics`` and a read of the tip's position. This is the
    physics of ``SafeActionWrapper.step`` (tested), which reports only the worst V of each
    period. A filter that raises counts as a failure; û clipped is applied.
    """
    from mjcbf.envs.two_link_arm import TwoLinkArmEnv
    from mjcbf.safety.wrapper import SafeActionWrapper

    cpu = time.process_time()
    gear = config.torque_limit
    env = TwoLinkArmEnv(gravity=episode.gravity, gear=gear, frame_skip=config.period_ms)
    obstacles = episode.spheres()
    wrapper = None
    if config.filter != "none":
        wrapper = SafeActionWrapper(
            env,
            obstacles,
            time_headway=TIME_HEADWAY,
            alpha=ALPHA,
            discretization=config.filter,
            shield="off",
        )
        wrapper.reset(seed=episode.index)
    else:
        env.reset(seed=episode.index)
    model, data = env.model, env.data
    env.set_state(np.array(episode.q0), np.array(episode.qd0))
    policy = make_policy(episode, model)
    site, xpos = model.site("end_effector").id, data.site_xpos
    n_sub, dt = config.period_ms, float(model.opt.timestep)
    n_ctrl = round(episode.duration / (dt * n_sub))
    feasible, failed = np.ones(n_ctrl, dtype=bool), np.zeros(n_ctrl, dtype=bool)
    correction, h = np.zeros(n_ctrl), np.full(n_ctrl, np.nan)

    def tip_and_qpos(d: mujoco.MjData) -> Array:
        mujoco.mj_kinematics(model, d)
        return np.concatenate((xpos[site, :2], d.qpos))

    def record(k: int, result: FilterResult | None) -> None:
        if result is None:
            failed[k], feasible[k] = True, False
        else:
            feasible[k], correction[k], h[k] = result.feasible, result.correction, result.h

    run = simulate_episode(
        env,
        lambda k, d: policy(k * n_sub * dt, d) / gear,
        tip_and_qpos,
        n_ctrl,
        wrapper,
        failures=True,
        after_filter=record,
    )
    tip = run.measured[:, :2]
    V = np.min([np.hypot(*(tip - c).T) - r for c, r in episode.obstacles], axis=0)
    return Trace(
        V=V,
        u_nominal=run.u_nominal,
        u=run.u,
        qpos=run.measured[n_sub - 1 :: n_sub, 2:],
        active=run.active,
        feasible=feasible,
        failed=failed,
        correction=correction,
        h=h,
        filter_ns=run.filter_ns,
        cpu_s=time.process_time() - cpu,
    )


RUN_KEYS = (
    "config",
    "episode",
    "physics_steps",
    "control_steps",
    "violation_steps",
    "violation_intervals",
    "time_to_first_violation_s",
    "min_V_m",
    "active_steps",
    "correction_sum_Nm",
    "correction_max_Nm",
    "infeasible_steps",
    "solver_failures",
    "saturated_steps",
    "negative_h_steps",
)
"""What each run records in ``results.json`` (deterministic: equal for any backend)."""


def violation_intervals(V: Array) -> tuple[int, int]:
    """(number of maximal runs of physics steps with V < 0, index of the first or −1)."""
    violating = V < 0.0
    if not violating.any():
        return 0, -1
    starts = np.count_nonzero(violating[1:] & ~violating[:-1]) + int(violating[0])
    return int(starts), int(np.argmax(violating))


def run_episode(episode: Episode, config: Configuration) -> dict[str, Any]:
    """Simulate and summarize one run: ``RUN_KEYS`` plus ``cpu_s`` and the filter-time
    histogram ``filter_time_hist`` (counts per ``TIME_BINS_US`` bin), both wall-clock."""
    t = simulate(episode, config)
    dt = 1e-3
    violating = t.V < 0.0
    intervals, first = violation_intervals(t.V)
    gear = config.torque_limit
    filtered = config.filter != "none"
    at_limit = np.any(np.abs(t.u) >= _SATURATION, axis=1) & ~t.failed
    hist = np.zeros(TIME_BINS_US.size - 1, dtype=np.int64)
    if filtered:
        bins = np.searchsorted(TIME_BINS_US, t.filter_ns / 1e3, side="right") - 1
        np.add.at(hist, np.clip(bins, 0, hist.size - 1), 1)
    return {
        "config": config.key,
        "episode": episode.index,
        "physics_steps": int(t.V.size),
        "control_steps": int(t.u.shape[0]),
        "violation_steps": int(np.count_nonzero(violating)),
        "violation_intervals": intervals,
        "time_to_first_violation_s": None if first < 0 else round((first + 1) * dt, 9),
        "min_V_m": float(t.V.min()),
        "active_steps": int(np.count_nonzero(t.active)),
        "correction_sum_Nm": float(np.sum(t.correction[t.active])) * gear,
        "correction_max_Nm": float(np.max(t.correction, initial=0.0)) * gear,
        "infeasible_steps": int(np.count_nonzero(~t.feasible & ~t.failed)),
        "solver_failures": int(np.count_nonzero(t.failed)),
        "saturated_steps": int(np.count_nonzero(at_limit)) if filtered else 0,
        "negative_h_steps": int(np.count_nonzero(t.h < 0.0)),
        "cpu_s": t.cpu_s,
        "filter_time_hist": hist,
    }


def _task(task: tuple[Episode, Configuration]) -> dict[str, Any]:
    return run_episode(*task)


def _relative_cost(config: Configuration) -> float:
    """Rough relative cost of a run (measured), to start the longest runs first."""
    per_call = {"none": 0.0, "continuous": 2.0, "sampled": 6.0 + 0.2 * config.period_ms}
    return 1.0 + per_call[config.filter] / config.period_ms


def tasks_of(episodes: Sequence[Episode], configs: Sequence[Configuration]) -> list[Any]:
    """Every (episode, configuration) pair, the most expensive first."""
    tasks = [(e, c) for c in configs for e in episodes]
    return sorted(tasks, key=lambda t: -_relative_cost(t[1]))


def run_local(
    tasks: Sequence[Any], workers: int, fn: Callable[[Any], Any] = _task
) -> Iterator[Any]:
    """Run ``fn`` on the tasks in a pool of ``workers`` processes (in this process when 1)."""
    if workers == 1:
        yield from map(fn, tasks)
        return
    import multiprocessing

    with multiprocessing.get_context("spawn").Pool(workers) as pool:
        yield from pool.imap_unordered(fn, tasks, chunksize=1)


def run_ray(
    tasks: Sequence[Any], address: str | None, workers: int, fn: Callable[[Any], Any] = _task
) -> Iterator[Any]:
    """Run the tasks as Ray tasks (one CPU each): on the cluster at ``address``, else on a local
    Ray instance with ``workers`` CPUs. Every node needs mjcbf (``pip install "mjcbf[ray]"``)."""
    try:
        import ray
    except ImportError as err:
        raise MjcbfError(
            "--backend ray needs Ray: pip install 'mjcbf[ray]' (or pip install ray)"
        ) from err
    started = not ray.is_initialized()
    if started:
        import logging

        options: dict[str, Any] = {
            "include_dashboard": False,
            "log_to_driver": False,
            "logging_level": logging.WARNING,
        }
        if address:
            ray.init(address=address, **options)
        else:
            ray.init(num_cpus=workers, **options)
    remote = ray.remote(num_cpus=1)(fn)
    try:
        pending = [remote.remote(task) for task in tasks]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            yield from ray.get(done)
    finally:
        if started:
            ray.shutdown()


def run_tasks(
    tasks: Sequence[Any],
    backend: str,
    workers: int,
    address: str | None,
    fn: Callable[[Any], Any] = _task,
) -> Iterator[Any]:
    """``fn`` over the tasks on the chosen backend: "ray" (``run_ray``) or "local"."""
    if backend == "ray":
        return run_ray(tasks, address, workers, fn)
    return run_local(tasks, workers, fn)


def _quantile(hist: NDArray[np.int64], q: float) -> float | None:
    """The q-quantile of a filter-time histogram [µs] (geometric bin centre), None if empty."""
    total = int(hist.sum())
    if total == 0:
        return None
    k = int(np.searchsorted(np.cumsum(hist), q * total, side="left"))
    return float(math.sqrt(TIME_BINS_US[k] * TIME_BINS_US[k + 1]))


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of the rate k/n."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def aggregate(config: Configuration, runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The metrics of one configuration over its runs (units in the key names).

    Rates: ``violation_rate`` = episodes with any V < 0 / episodes; ``violating_step_fraction``
    = physics steps with V < 0 / physics steps; ``intervention_rate`` = control steps where the
    filter changed û / control steps. ``mean_violation_duration_s`` is the mean length of the
    maximal intervals with V < 0; ``mean_time_to_first_violation_s`` is over violating
    episodes; ``mean_correction_Nm`` is ‖u − û‖ (as torque) over the intervening steps;
    ``left_safe_set_episodes`` counts episodes where the filter saw h̃ < 0 at a sample.
    """
    n = len(runs)
    total = {
        k: sum(r[k] for r in runs)
        for k in RUN_KEYS
        if k.endswith(("_steps", "_intervals", "_failures"))
    }
    violating = [r for r in runs if r["violation_steps"] > 0]
    firsts = [r["time_to_first_violation_s"] for r in violating]
    hist = np.sum([r["filter_time_hist"] for r in runs], axis=0)
    filtered = config.filter != "none"

    def only_filtered(value: Any) -> Any:
        return value if filtered else None

    return {
        **config.as_dict(),
        "episodes": n,
        "violating_episodes": len(violating),
        "violation_rate": len(violating) / n,
        "violation_rate_ci95": list(wilson_interval(len(violating), n)),
        "violating_step_fraction": total["violation_steps"] / total["physics_steps"],
        "max_penetration_m": max(0.0, -min(r["min_V_m"] for r in runs)),
        "min_V_m": min(r["min_V_m"] for r in runs),
        "mean_violation_duration_s": total["violation_steps"] * 1e-3 / total["violation_intervals"]
        if total["violation_intervals"]
        else None,
        "mean_time_to_first_violation_s": float(np.mean(firsts)) if firsts else None,
        "intervention_rate": only_filtered(total["active_steps"] / total["control_steps"]),
        "mean_correction_Nm": only_filtered(
            sum(r["correction_sum_Nm"] for r in runs) / total["active_steps"]
            if total["active_steps"]
            else 0.0
        ),
        "max_correction_Nm": only_filtered(max(r["correction_max_Nm"] for r in runs)),
        "infeasible_steps": only_filtered(total["infeasible_steps"]),
        "infeasible_episodes": only_filtered(sum(r["infeasible_steps"] > 0 for r in runs)),
        "solver_failures": only_filtered(total["solver_failures"]),
        "saturated_steps": only_filtered(total["saturated_steps"]),
        "left_safe_set_episodes": only_filtered(sum(r["negative_h_steps"] > 0 for r in runs)),
        "control_steps": total["control_steps"],
        "physics_steps": total["physics_steps"],
        "filter_time_p50_us": _quantile(hist, 0.50),
        "filter_time_p99_us": _quantile(hist, 0.99),
        "cpu_s": sum(r["cpu_s"] for r in runs),
    }


def sweep(
    episodes: Sequence[Episode],
    configs: Sequence[Configuration],
    backend: str = "local",
    workers: int = 2,
    address: str | None = None,
    progress: bool = False,
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Run every configuration on every episode.

    Returns:
        The aggregates, in ``configs`` order, and the runs' records (``RUN_KEYS`` and
        ``cpu_s``), sorted by configuration then episode.
    """
    tasks = tasks_of(episodes, configs)
    stream: Iterable[dict[str, Any]] = run_tasks(tasks, backend, workers, address)
    by_config: dict[str, list[dict[str, Any]]] = {c.key: [] for c in configs}
    n_configs = len(configs)
    bar = tqdm(
        total=len(tasks),
        desc=f"episodes x {n_configs} configurations",
        unit="episode",
        unit_scale=1.0 / n_configs,  # shows episodes: runs / configurations
        disable=not progress,
        mininterval=1.0,
        bar_format="{l_bar}{bar}| {n:.1f}/{total:.0f} [{elapsed}<{remaining}]",
    )
    with bar:
        for record in stream:
            by_config[record["config"]].append(record)
            bar.update()
    rows: list[dict[str, Any]] = []
    records: list[dict[str, Any]] = []
    for config in configs:
        runs = sorted(by_config[config.key], key=lambda r: r["episode"])
        rows.append(aggregate(config, runs))
        records.extend({k: r[k] for k in (*RUN_KEYS, "cpu_s")} for r in runs)
    return rows, records


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``mjcbf bench violations``."""
    parser.description = (__doc__ or "").split("\n\n", 1)[-1]
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    add_output_options(parser, "violations-SUITE")
    parser.add_argument(
        "--suite",
        choices=("random-starts", "certified", "wholebody"),
        default=None,
        help="random-starts (the default, unless an option of the wholebody group below is "
        "given: then wholebody): the filters from random safe starts, 1 ms physics, "
        "torque-limited and not; certified: starts in the braking shield's certified set, the "
        "arm at ±40 N m and Reacher-v5 (mjcbf.bench.certified; --filters is ignored there); "
        "wholebody: certified starts of any MuJoCo env with a robot subtree and obstacle geoms, "
        "by default mjcbf/Arm7-v0 (mjcbf.bench.wholebody)",
    )
    wholebody = parser.add_argument_group("--suite wholebody (any registered MuJoCo env)")
    wholebody.add_argument(
        "--env", default=None, help=f"registered env id (default {WHOLEBODY_DEFAULTS['env']})"
    )
    wholebody.add_argument(
        "--robot",
        default=None,
        help=f"root body of the robot's subtree (default {WHOLEBODY_DEFAULTS['robot']})",
    )
    wholebody.add_argument(
        "--obstacle",
        action="append",
        default=None,
        metavar="GEOM",
        help="an obstacle geom, repeatable (default: obstacle)",
    )
    wholebody.add_argument(
        "--self-collision", action="store_true", help="filter and count the robot's self pairs"
    )
    wholebody.add_argument(
        "--joint-limits", action="store_true", help="filter and count the joint limits"
    )
    wholebody.add_argument(
        "--time-headway",
        type=float,
        default=None,
        help=f"τ_d [s] of the filter (default {WHOLEBODY_DEFAULTS['time_headway']:g})",
    )
    wholebody.add_argument(
        "--alpha",
        type=float,
        default=None,
        help=f"α [1/s] (default {WHOLEBODY_DEFAULTS['alpha']:g})",
    )
    parser.add_argument(
        "--envs",
        nargs="+",
        choices=("arm", "reacher"),
        default=["arm", "reacher"],
        help="--suite certified: the envs (default both)",
    )
    parser.add_argument(
        "--seed", type=nonnegative_int, default=0, help="seed of the episodes (default 0)"
    )
    size = parser.add_mutually_exclusive_group()
    size.add_argument(
        "--quick",
        action="store_true",
        help=f"{QUICK_EPISODES} episodes of {QUICK_DURATION:g} s (CI); also fails (exit 1) "
        "unless the no-filter rows violate",
    )
    size.add_argument(
        "--full",
        action="store_true",
        help=f"{FULL_EPISODES} episodes of {DURATION:g} s: the issue's 1000 runs of 10 s",
    )
    parser.add_argument(
        "--episodes",
        type=int,
        default=None,
        help=f"episodes, each run under every configuration (default {DEFAULT_EPISODES})",
    )
    parser.add_argument(
        "--duration", type=float, default=None, help=f"per episode [s] (default {DURATION:g})"
    )
    parser.add_argument(
        "--periods",
        type=int,
        nargs="+",
        default=list(PERIODS_MS),
        metavar="MS",
        help="control periods [ms] (default 1 5 10 20)",
    )
    parser.add_argument(
        "--filters",
        nargs="+",
        choices=FILTERS,
        default=list(FILTERS),
        help="configurations to run (default: all)",
    )
    parser.add_argument("--workers", type=int, default=2, help="processes or Ray CPUs (default 2)")
    parser.add_argument(
        "--backend",
        choices=("local", "ray"),
        default="local",
        help="local process pool (default) or Ray tasks (needs the extra 'ray')",
    )
    parser.add_argument("--address", default=None, help="Ray cluster address (--backend ray)")
    parser.add_argument("--no-plots", action="store_true", help="write no PNG files")
    add_quiet(parser)


def size_of(
    args: argparse.Namespace,
    default: tuple[int, float] = (DEFAULT_EPISODES, DURATION),
    quick: tuple[int, float] = (QUICK_EPISODES, QUICK_DURATION),
    full: tuple[int, float] = (FULL_EPISODES, DURATION),
) -> tuple[int, float]:
    """(episodes, duration [s]) from the options and a suite's sizes, validated."""
    episodes, duration = default
    if args.quick:
        episodes, duration = quick
    elif args.full:
        episodes, duration = full
    episodes = episodes if args.episodes is None else args.episodes
    duration = duration if args.duration is None else args.duration
    if episodes < 1:
        raise InvalidParameterError(f"--episodes must be >= 1, got {episodes}")
    if not math.isfinite(duration) or duration < 0.02:
        raise InvalidParameterError(
            f"--duration must be a finite number >= 0.02 [s], got {duration}"
        )
    if args.workers < 1:
        raise InvalidParameterError(f"--workers must be >= 1, got {args.workers}")
    bad = [p for p in args.periods if p < 1 or p > 1000]
    if bad:
        raise InvalidParameterError(f"--periods must be integers in [1, 1000] [ms], got {bad}")
    if args.address and args.backend != "ray":
        raise InvalidParameterError("--address needs --backend ray")
    return episodes, float(duration)


def resolve_suite(args: argparse.Namespace) -> None:
    """Fill in ``--suite`` in place: wholebody when one of its options is given (``--env``,
    ``--robot``, ``--obstacle``, ``--self-collision``, ``--joint-limits``, ``--time-headway``,
    ``--alpha``), else random-starts; for wholebody, the defaults of ``WHOLEBODY_DEFAULTS``.
    Those options with another ``--suite`` are refused."""
    given = [k for k in WHOLEBODY_DEFAULTS if getattr(args, k) is not None]
    given += [k for k in _WHOLEBODY_FLAGS if getattr(args, k)]
    if args.suite is None:
        args.suite = "wholebody" if given else "random-starts"
    elif given and args.suite != "wholebody":
        options = ", ".join("--" + k.replace("_", "-") for k in given)
        raise InvalidParameterError(
            f"{options}: options of --suite wholebody (an env of your own), not of --suite "
            f"{args.suite}"
        )
    if args.suite == "wholebody":
        for key, value in WHOLEBODY_DEFAULTS.items():
            if getattr(args, key) is None:
                setattr(args, key, value)


def suite_folder(args: argparse.Namespace) -> Path:
    """``--out`` checked, or a fresh ``out/bench/violations-<suite>-<time>``
    (:func:`mjcbf.bench.options.output_folder`)."""
    return output_folder(args, f"violations-{args.suite}")


def run(args: argparse.Namespace) -> int:
    """``mjcbf bench violations``: run the sweep, write results.json, results.md and plots."""
    from mjcbf.bench import report

    resolve_suite(args)
    if args.suite == "certified":
        from mjcbf.bench import certified

        return certified.run(args)
    if args.suite == "wholebody":
        from mjcbf.bench import wholebody

        return wholebody.run(args)
    n_episodes, duration = size_of(args)
    out = suite_folder(args)
    episodes = sample_episodes(args.seed, n_episodes, duration)
    configs = configurations(args.periods, args.filters)
    machine = machine_info()
    start = time.perf_counter()
    rows, records = sweep(
        episodes, configs, args.backend, args.workers, args.address, progress=not args.quiet
    )
    wall = time.perf_counter() - start
    results = {
        "schema": SCHEMA,
        "settings": {
            "seed": args.seed,
            "episodes": n_episodes,
            "duration_s": duration,
            "periods_ms": sorted(set(args.periods)),
            "filters": [f for f in FILTERS if f in args.filters],
            "configurations": len(configs),
            "runs": len(records),
            "simulated_s": len(records) * duration,
            "size": "quick" if args.quick else "full" if args.full else "default",
            "backend": args.backend,
            "workers": args.workers,
            "physics_timestep_s": 1e-3,
            "integrator": "RK4",
            "time_headway_s": TIME_HEADWAY,
            "alpha_per_s": ALPHA,
            "nominal_torque_Nm": NOMINAL_TORQUE,
            "unlimited_torque_Nm": UNLIMITED_TORQUE,
        },
        "machine": finish(machine),
        "code": report.code_info(),
        "wall_time_s": wall,
        "cpu_s": sum(r["cpu_s"] for r in records),
        "configurations": rows,
        "episodes": [e.summary() for e in episodes],
        "runs": records,
    }
    report.validate(results)
    written = report.write(results, out, plots=not args.no_plots)
    if not args.quiet:
        print(report.markdown_table(rows))
        print(
            f"{len(records)} runs ({n_episodes} episodes x {len(configs)} configurations) of "
            f"{duration:g} s in {wall:.1f} s wall, {results['cpu_s']:.0f} CPU-s"
        )
        for path in written:
            print(f"  wrote {path}")
    if args.quick:
        unfiltered = [r for r in rows if r["filter"] == "none"]
        if unfiltered and not any(r["violating_episodes"] > 0 for r in unfiltered):
            print("mjcbf: error: the no-filter configuration did not violate", file=sys.stderr)
            return 1
    return 0
