"""Outputs of ``mjcbf bench violations``: results.json (validated), results.md, plots, machine."""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mjcbf.bench import files, machine
from mjcbf.errors import MjcbfError

RESULTS = "results.json"
TABLE = "results.md"
MACHINE = "machine.json"
PLOT_PERIOD = "violations_vs_period.png"
PLOT_HISTOGRAM = "min_V_histogram.png"

SETTINGS_KEYS = {
    "seed": int,
    "episodes": int,
    "duration_s": float,
    "periods_ms": list,
    "filters": list,
    "configurations": int,
    "runs": int,
    "simulated_s": float,
    "size": str,
    "backend": str,
    "workers": int,
}
# metric: (type, nullable); None is allowed where it is marked so (e.g. no filter, no violation)
ROW_KEYS: dict[str, tuple[type | tuple[type, ...], bool]] = {
    "key": (str, False),
    "family": (str, False),
    "filter": (str, False),
    "torque_limited": (bool, False),
    "torque_limit_Nm": (float, False),
    "period_ms": (int, False),
    "episodes": (int, False),
    "violating_episodes": (int, False),
    "violation_rate": (float, False),
    "violation_rate_ci95": (list, False),
    "violating_step_fraction": (float, False),
    "max_penetration_m": (float, False),
    "min_V_m": (float, False),
    "mean_violation_duration_s": (float, True),
    "mean_time_to_first_violation_s": (float, True),
    "intervention_rate": (float, True),
    "mean_correction_Nm": (float, True),
    "max_correction_Nm": (float, True),
    "infeasible_steps": (int, True),
    "infeasible_episodes": (int, True),
    "solver_failures": (int, True),
    "saturated_steps": (int, True),
    "left_safe_set_episodes": (int, True),
    "control_steps": (int, False),
    "physics_steps": (int, False),
    "filter_time_p50_us": (float, True),
    "filter_time_p99_us": (float, True),
    "cpu_s": (float, False),
}
_FRACTIONS = ("violation_rate", "violating_step_fraction", "intervention_rate")


class ResultsSchemaError(MjcbfError):
    """results.json does not have the keys, types or values that ``validate`` requires."""


def _check(ok: bool, message: str) -> None:
    if not ok:
        raise ResultsSchemaError(f"results.json: {message}")


def _is(value: Any, kind: type | tuple[type, ...]) -> bool:
    if kind is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if kind is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, kind)


def validate(results: dict[str, Any]) -> None:
    """Check the structure and the invariants of a results dict; ``ResultsSchemaError`` if not.

    Invariants: one row per configuration with every metric of ``ROW_KEYS`` of the right type;
    rates in [0, 1]; episodes x configurations runs; the no-filter rows have no filter metrics;
    violating episodes ≤ episodes; a row violates iff its max penetration is > 0.
    """
    from mjcbf.bench.violations import RUN_KEYS, SCHEMA

    _check(results.get("schema") == SCHEMA, f"schema must be {SCHEMA!r}")
    for key in ("settings", "machine", "code", "configurations", "episodes", "runs", "wall_time_s"):
        _check(key in results, f"missing key {key!r}")
    settings = results["settings"]
    for key, setting_kind in SETTINGS_KEYS.items():
        _check(
            _is(settings.get(key), setting_kind), f"settings.{key} must be {setting_kind.__name__}"
        )
    rows, runs = results["configurations"], results["runs"]
    _check(len(rows) == settings["configurations"], "one row per configuration")
    _check(len(results["episodes"]) == settings["episodes"], "one entry per episode")
    _check(len(runs) == settings["episodes"] * len(rows), "episodes x configurations runs")
    for row in rows:
        name = row.get("key", "?")
        for key, (kind, nullable) in ROW_KEYS.items():
            _check(key in row, f"row {name}: missing {key!r}")
            value = row[key]
            _check(
                (value is None and nullable) or _is(value, kind),
                f"row {name}: {key} = {value!r} is not {getattr(kind, '__name__', kind)}",
            )
        for key in _FRACTIONS:
            _check(row[key] is None or 0.0 <= row[key] <= 1.0, f"row {name}: {key} in [0, 1]")
        _check(row["episodes"] == settings["episodes"], f"row {name}: every episode ran")
        _check(0 <= row["violating_episodes"] <= row["episodes"], f"row {name}: violating")
        _check(
            (row["violating_episodes"] > 0) == (row["max_penetration_m"] > 0.0),
            f"row {name}: violating episodes iff penetration > 0",
        )
        no_filter = row["filter"] == "none"
        _check(
            (row["intervention_rate"] is None) == no_filter,
            f"row {name}: filter metrics exactly for filtered rows",
        )
    for record in runs:
        _check(set(RUN_KEYS) <= set(record), f"run {record.get('config')}: missing keys")


def code_info() -> dict[str, Any]:
    """The mjcbf version and, in a git checkout, its commit and whether files differ from it."""
    import subprocess

    import mjcbf

    info: dict[str, Any] = {"mjcbf": mjcbf.__version__, "git_commit": None, "git_dirty": None}
    root = Path(mjcbf.__file__).resolve().parent.parent
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10
        )
        status = subprocess.run(
            ["git", "status", "--porcelain", "--", "mjcbf"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.SubprocessError):
        return info
    if commit.returncode == 0:
        info["git_commit"] = commit.stdout.strip()
        info["git_dirty"] = bool(status.stdout.strip())
    return info


def percentile_us(ns: NDArray[np.int64], q: float) -> float | None:
    """The q-th percentile [µs] of times in nanoseconds, or None when there are none."""
    return float(np.percentile(ns, q)) / 1e3 if ns.size else None


def fmt(value: float | None, spec: str, scale: float = 1.0) -> str:
    """``value · scale`` formatted by ``spec``, or "–" for None (not measured)."""
    if value is None:
        return "–"
    return format(value if scale == 1.0 else value * scale, spec)


def table(header: Sequence[str], lines: Sequence[Sequence[str]]) -> str:
    """A Markdown table: the header row, the separator, one row per entry of ``lines``."""
    rows = [header, ["---"] * len(header), *lines]
    return "\n".join("| " + " | ".join(row) + " |" for row in rows) + "\n"


def markdown_table(rows: Sequence[dict[str, Any]]) -> str:
    """The results as a markdown table, one line per configuration."""
    head = (
        "| configuration | T [ms] | episodes | violation rate (95 % CI) | violating steps | "
        "max depth [mm] | mean duration [s] | first violation [s] | intervention rate | "
        "correction mean / max [N m] | infeasible steps | h̃ < 0 episodes | solver failures | "
        "filter p50 / p99 [µs] |"
    )
    lines = [head, "|" + "---|" * 14]
    for r in rows:
        lo, hi = r["violation_rate_ci95"]
        filtered = r["filter"] != "none"
        lines.append(
            f"| {r['family']} | {r['period_ms']} | {r['episodes']} | "
            f"{r['violation_rate']:.1%} ({lo:.0%}–{hi:.0%}) | "
            f"{r['violating_step_fraction']:.2%} | "
            f"{fmt(r['max_penetration_m'], '.3g', 1e3)} | "
            f"{fmt(r['mean_violation_duration_s'], '.3g')} | "
            f"{fmt(r['mean_time_to_first_violation_s'], '.2f')} | "
            f"{fmt(r['intervention_rate'], '.1%')} | "
            + (
                f"{r['mean_correction_Nm']:.3g} / {r['max_correction_Nm']:.3g} | "
                f"{r['infeasible_steps']} | {r['left_safe_set_episodes']} | "
                f"{r['solver_failures']} | "
                f"{fmt(r['filter_time_p50_us'], '.0f')} / {fmt(r['filter_time_p99_us'], '.0f')} |"
                if filtered
                else "– | – | – | – | – |"
            )
        )
    return "\n".join(lines)


def _families(rows: Sequence[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    out: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        out.setdefault(r["family"], []).append(r)
    return out


def plot_vs_period(rows: Sequence[dict[str, Any]], path: Path) -> None:
    """Violation rate (with 95 % CI) and max penetration depth against the control period."""
    from matplotlib.figure import Figure  # an Agg canvas on save; pyplot's state untouched
    from matplotlib.ticker import ScalarFormatter

    fig = Figure(figsize=(11, 4.2), layout="constrained")
    ax_rate, ax_depth = fig.subplots(1, 2)
    families = _families(rows)
    styles = ["-", "--", "-.", ":", (0, (5, 1)), (0, (3, 1, 1, 1))]
    for i, (family, rs) in enumerate(families.items()):
        rs = sorted(rs, key=lambda r: r["period_ms"])
        shift = 1.0 + 0.035 * (i - (len(families) - 1) / 2)  # side by side on the log axis
        T = [r["period_ms"] * shift for r in rs]
        style = {"linestyle": styles[i % len(styles)], "marker": "os^vDP"[i % 6]}
        rate = np.array([r["violation_rate"] for r in rs])
        ci = np.array([r["violation_rate_ci95"] for r in rs])
        err = np.abs(ci.T - rate)
        ax_rate.errorbar(T, 100 * rate, yerr=100 * err, capsize=3, label=family, **style)
        ax_depth.plot(T, [1e3 * r["max_penetration_m"] for r in rs], label=family, **style)
    ax_rate.set(xlabel="control period T [ms]", ylabel="episodes with V < 0 [%]")
    ax_rate.set_title("violation rate (95 % Wilson CI)")
    ax_depth.set(xlabel="control period T [ms]", ylabel="max penetration depth [mm]")
    ax_depth.set_yscale("symlog", linthresh=1e-3)
    ax_depth.set_title("max penetration depth (symlog; 0 = none)")
    for ax in (ax_rate, ax_depth):
        ax.set_xscale("log")
        ax.set_xticks(sorted({r["period_ms"] for r in rows}))
        ax.get_xaxis().set_major_formatter(ScalarFormatter())
        ax.grid(True, alpha=0.3)
    ax_rate.legend(fontsize=8)
    fig.savefig(path, dpi=110)


def plot_min_V_histogram(
    rows: Sequence[dict[str, Any]], runs: Sequence[dict[str, Any]], path: Path
) -> None:
    """Histogram of each episode's min V, one panel per control period, one line per family."""
    from matplotlib.figure import Figure  # an Agg canvas on save; pyplot's state untouched

    periods = sorted({r["period_ms"] for r in rows})
    min_V: dict[str, list[float]] = {}
    for run in runs:
        min_V.setdefault(run["config"], []).append(run["min_V_m"])
    lo, hi = -0.25, 0.5
    edges = np.linspace(lo, hi, 61)
    fig = Figure(figsize=(3.4 * len(periods) + 1, 3.6))
    axes = fig.subplots(1, len(periods), sharey=True, squeeze=False)
    for ax, period in zip(axes[0], periods, strict=True):
        at_period = [r for r in rows if r["period_ms"] == period]
        for i, r in enumerate(at_period):
            values = np.clip(min_V.get(r["key"], []), lo, hi - 1e-9)
            ax.hist(
                values,
                bins=edges,
                histtype="step",
                linewidth=2.2 - 0.3 * i,
                linestyle=["-", "--", "-.", ":", (0, (5, 1))][i % 5],
                label=r["family"],
            )
        ax.axvline(0.0, color="k", linewidth=0.8)
        ax.set(xlabel="episode's min V [m] (clipped to [−0.25, 0.5])", title=f"T = {period} ms")
        ax.grid(True, alpha=0.3)
    axes[0][0].set_ylabel("episodes")
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def _describe(results: dict[str, Any]) -> list[str]:
    s, m, c = results["settings"], results["machine"], results["code"]
    episodes = results["episodes"]
    policies = Counter(e["policy"] for e in episodes)
    gravity = Counter(e["gravity"] for e in episodes)
    n_obst = Counter(len(e["obstacles"]) for e in episodes)
    refs = Counter(e["reference_kind"] for e in episodes)
    return [
        f"- Run: `{s['size']}` size, {s['episodes']} episodes x {s['configurations']} "
        f"configurations = {s['runs']} runs of {s['duration_s']:g} s "
        f"({s['simulated_s']:g} s simulated), seed {s['seed']}, backend `{s['backend']}`, "
        f"{s['workers']} workers. Sizes: default 24 episodes (each policy x reference x gravity "
        "twice) x 20 configurations, sized for 5 minutes on 2 cores; `--full` 50 episodes = "
        "1000 runs of 10 s; `--quick` 3 episodes of 2 s.",
        f"- Time: {results['wall_time_s']:.0f} s wall, {results['cpu_s']:.0f} CPU-s in the runs "
        f"({results['cpu_s'] / max(s['workers'], 1):.0f} s if the {s['workers']} workers had "
        "their cores to themselves).",
        f"- Machine: {machine.describe(m)}.",
        f"- Code: mjcbf {c['mjcbf']}, commit {c['git_commit'] or 'unknown'}"
        + (
            " with local changes under mjcbf/ (uncommitted or untracked files)."
            if c["git_dirty"]
            else "."
        ),
        "- Episodes: policies "
        + ", ".join(f"{k} {v}" for k, v in sorted(policies.items()))
        + "; gravity "
        + ", ".join(f"{k:g} m/s² {v}" for k, v in sorted(gravity.items()))
        + "; obstacles "
        + ", ".join(f"{k}: {v}" for k, v in sorted(n_obst.items()))
        + "; reference "
        + ", ".join(f"{k} {v}" for k, v in sorted(refs.items()))
        + ".",
    ]


_MEANING = """\
What the rows mean (details: `mjcbf bench violations --help`, `mjcbf/bench/episodes.py`):

- **no filter**: the nominal policy alone.
- **paper CBF (continuous)**: the paper's time-headway CBF as built,
  `SafeActionWrapper(discretization="continuous")`: dh̃/dt + α(h̃) ≥ 0 at each sample
  (Eq. 15), τ_d = 1.8 s, α(h̃) = 1 s⁻¹ · h̃.
- **sampled-data CBF**: the project's default, `discretization="sampled"`: h̃ and V imposed on
  MuJoCo's own prediction of the next control period.
- **torque-limited**: the actuators saturate at ±{nominal:g} N m per joint, the nominal policies'
  own range, and the filter's QP has those bounds. **unlimited**: they saturate at ±{unlimited:g}
  N m, 20 x the nominal's range (`saturated_steps` in results.json counts the control steps
  where a filter reached it). The no-filter rows are the same under either limit.
- **T**: control period; the ctrl is held for T / 1 ms RK4 physics steps (ZOH).

Metrics, from V recomputed from qpos after every physics step: violation rate = episodes with any
V < 0 (95 % Wilson interval); violating steps = fraction of physics steps with V < 0; max depth =
max over episodes of −min V; mean duration = mean length of the intervals with V < 0; first
violation = mean time of the first V < 0 over violating episodes; intervention rate = control
steps where the filter changed the action; correction = ‖u − û‖ as torque over intervening steps;
infeasible steps = control steps where no ctrl within the bounds met every CBF row (the filter
applied its best effort); h̃ < 0 episodes = episodes where the filter saw h̃ < 0 at a sample (the
state had left the barrier's safe set; α(h̃) then only pulls h̃ back at rate γ); solver failures =
calls that raised or returned a non-finite ctrl; filter time = wall time of one
`SafeActionWrapper.action` call (its `mj_forward` included), histogram quantiles over all calls.
"""


def failure_breakdown(results: dict[str, Any]) -> list[str]:
    """Per filtered family: its violating runs, and how many of them had infeasible QP steps or
    had left the barrier's safe set (h̃ < 0 at a sample), as markdown bullets."""
    family = {r["key"]: r["family"] for r in results["configurations"] if r["filter"] != "none"}
    counts: dict[str, list[int]] = {}
    for run in results["runs"]:
        if run["config"] not in family:
            continue
        c = counts.setdefault(family[run["config"]], [0, 0, 0, 0])
        c[0] += 1
        if run["violation_steps"] > 0:
            c[1] += 1
            c[2] += run["infeasible_steps"] > 0
            c[3] += run["negative_h_steps"] > 0
    return [
        f"- {name}: {v} of {n} runs violated; of these, {inf} had infeasible steps and "
        f"{neg} had left the safe set (h̃ < 0) at some sample."
        for name, (n, v, inf, neg) in counts.items()
    ]


def results_markdown(results: dict[str, Any], plots: bool) -> str:
    """results.md: what was run, on what, the table, what the rows mean, the plots."""
    s = results["settings"]
    lines = [
        "# Violation benchmark",
        "",
        "Generated by `mjcbf bench violations`; the numbers below are in `results.json`.",
        "",
        *_describe(results),
        "",
        markdown_table(results["configurations"]),
        "",
        _MEANING.format(nominal=s["nominal_torque_Nm"], unlimited=s["unlimited_torque_Nm"]),
        "Where the filters' runs violated (all periods together):",
        "",
        *failure_breakdown(results),
        "",
    ]
    if plots:
        lines += [
            f"![violation rate and depth against the control period]({PLOT_PERIOD})",
            "",
            f"![histogram of each episode's min V]({PLOT_HISTOGRAM})",
            "",
        ]
    return "\n".join(lines)


def write(results: dict[str, Any], out: Path, plots: bool = True) -> list[Path]:
    """Write results.json, results.md, machine.json and (``plots``) the PNGs into ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / RESULTS, out / TABLE, out / MACHINE]
    files.write_results(out, results)
    paths[1].write_text(results_markdown(results, plots))
    files.write_json(paths[2], results["machine"])
    if plots:
        plot_vs_period(results["configurations"], out / PLOT_PERIOD)
        plot_min_V_histogram(results["configurations"], results["runs"], out / PLOT_HISTOGRAM)
        paths += [out / PLOT_PERIOD, out / PLOT_HISTOGRAM]
    return paths
