"""The paper's figures (Figs. 4-11) for one run, or two runs on the same axes, as PNG files.

Figures are built on :class:`matplotlib.figure.Figure` with an Agg canvas, never through
``pyplot``: no global backend is switched (``matplotlib.use``), nothing is kept open, and it works
the same on a headless machine or next to a user's interactive backend.

Per figure (one run, or two runs overlaid, e.g. unfiltered and filtered):

- ``film_strip``: snapshots of the arm (Figs. 4/8): obstacle red, reference green, tip trail; one
  row of snapshots per run.
- ``q``: joint angles q(t) [rad] and the reference r (Figs. 5/9).
- ``torque``: joint torques τ(t) [N·m], applied and nominal, τ = gear·u (Figs. 6/10).
- ``h``: the barrier h̃(t) [m] of Eq. 8 with its zero line (Figs. 7/11).
- ``V``: the distance V(t) [m] of the tip to the obstacle's surface, zero = on the surface.

For runs of any env (:func:`mjcbf.simulate.run_env`) the figures draw only what was recorded,
nothing of the 2-link arm's formulas: ``h`` and ``V`` (min over every robot–obstacle pair) as
above, and ``ctrl``: u (applied) and û (nominal) per actuator, one small panel each.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle
from numpy.typing import NDArray

from mjcbf.envs.analytic import elbow_position, forward_kinematics
from mjcbf.errors import InvalidParameterError
from mjcbf.validate import positive

if TYPE_CHECKING:
    from mjcbf.simulate import AnyRun, Run

Array = NDArray[np.float64]

FIGURE_NAMES = ("film_strip", "q", "torque", "h", "V")
"""Keys of :func:`write_figures`'s result for paper runs; each is also the PNG's file stem."""

ENV_FIGURE_NAMES = ("ctrl", "h", "V")
"""Keys of :func:`write_figures`'s result for env runs (:func:`mjcbf.simulate.run_env`)."""

MIN_PIXELS, MAX_PIXELS = 200, 8000  # [px] accepted figure width and height
SNAPSHOTS_ONE_RUN = (2, 4)  # film strip grid (rows, columns) for one run, as in Figs. 4/8
SNAPSHOTS_PER_RUN = 6  # snapshots per row when two runs are compared
_RUN_COLOURS = {False: "tab:orange", True: "tab:blue"}  # by RunConfig.filtered
_OBSTACLE_RGBA = (0.9, 0.1, 0.1, 0.4)
_REFERENCE_RGBA = (0.1, 0.7, 0.2, 0.7)
_ARM_COLOUR = "#3f5a99"
_TRAIL_COLOUR = "tab:orange"
_MARGIN = 0.25  # [m] around the arm's and obstacle's extent in the film strip
_CTRL_COLUMNS = 4  # at most this many actuator panels per row in the ctrl figure


# --- helpers --------------------------------------------------------------------------------
def _check_runs(runs: Sequence[AnyRun]) -> list[AnyRun]:
    runs = list(runs)
    if len(runs) not in (1, 2):
        raise InvalidParameterError(f"runs must hold 1 run or 2 runs to compare, got {len(runs)}")
    return runs


def _is_env_run(run: AnyRun) -> bool:
    from mjcbf.simulate import EnvRun

    return isinstance(run, EnvRun)


def _paper_runs(runs: Sequence[AnyRun], figure: str) -> list[Run]:
    """The runs of a figure of the 2-link arm's formulas: paper runs only."""
    runs = _check_runs(runs)
    if any(_is_env_run(run) for run in runs):
        raise InvalidParameterError(
            f"the {figure} figure draws the paper's 2-link arm; env runs have the figures "
            f"{', '.join(ENV_FIGURE_NAMES)}"
        )
    return runs  # type: ignore[return-value]


def _check_pixels(name: str, value: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise InvalidParameterError(f"{name} must be an integer [px], got {value!r}")
    if not MIN_PIXELS <= value <= MAX_PIXELS:
        raise InvalidParameterError(
            f"{name} must be in [{MIN_PIXELS}, {MAX_PIXELS}] [px], got {value}"
        )
    return int(value)


def _check_dpi(dpi: float) -> float:
    return positive("dpi", dpi)


def run_label(run: AnyRun) -> str:
    """The run's label, "filtered" or "unfiltered": its legend entry and film strip row title."""
    return "filtered" if run.config.filtered else "unfiltered"


def _labels(runs: Sequence[AnyRun]) -> list[str]:
    labels = [run_label(run) for run in runs]
    if len(set(labels)) < len(labels):  # two runs of the same kind: tell them apart
        labels = [
            f"{label} ({run.name}, τ_d={run.config.time_headway:g} s, γ={run.config.alpha:g}/s)"
            for label, run in zip(labels, runs, strict=True)
        ]
    return labels


def _colours(runs: Sequence[AnyRun]) -> list[str]:
    if len(runs) == 2 and runs[0].config.filtered == runs[1].config.filtered:
        return ["tab:orange", "tab:blue"]
    return [_RUN_COLOURS[bool(run.config.filtered)] for run in runs]


def _title(quantity: str, runs: Sequence[AnyRun]) -> str:
    names = ", ".join(sorted({run.name for run in runs}))
    which = " vs ".join(_labels(runs)) if len(runs) == 2 else run_label(runs[0])
    kind = "" if all(_is_env_run(run) for run in runs) else " scenario"
    return f"{quantity}: {names}{kind}, {which}"


def _figure(width_px: int, height_px: int, dpi: float) -> Figure:
    width_px = _check_pixels("width_px", width_px)
    height_px = _check_pixels("height_px", height_px)
    dpi = _check_dpi(dpi)
    figure = Figure(figsize=(width_px / dpi, height_px / dpi), dpi=dpi, layout="constrained")
    FigureCanvasAgg(figure)
    return figure


def _zero_line(ax: Axes, text: str) -> None:
    ax.axhline(0.0, color="black", linewidth=1.0, linestyle="--", label=text)
    ax.axhspan(-1e9, 0.0, color=_OBSTACLE_RGBA[:3], alpha=0.08, label="_unsafe")


def _time_axis(ax: Axes, runs: Sequence[AnyRun]) -> None:
    ax.set_xlim(0.0, max(float(run.trajectory["t"][-1]) for run in runs))
    ax.grid(True, alpha=0.3)


def _applied_and_nominal(
    ax: Any,
    run: Any,
    applied: Array,
    nominal: Array,
    label: str,
    colour: str,
    words: tuple[str, str, str],
) -> None:
    """The applied action (solid) and, for a filtered run, the nominal one (dashed) against t;
    ``words``: the labels of the nominal, the applied, and the applied of an unfiltered run."""
    t = run.trajectory["t"]
    if run.config.filtered:
        ax.plot(
            t,
            nominal,
            color=colour,
            linestyle="--",
            linewidth=1.0,
            alpha=0.8,
            label=f"{label}: {words[0]}",
        )
        ax.plot(t, applied, color=colour, linewidth=1.5, label=f"{label}: {words[1]}")
    else:  # nothing filters the nominal action: applied = nominal
        ax.plot(t, applied, color=colour, linewidth=1.5, label=f"{label}: {words[2]}")


def _zero_crossing_figure(
    runs: Sequence[AnyRun],
    key: str,
    ylabel: str,
    title: str,
    zero_label: str,
    size: tuple[int, int, float],
) -> Figure:
    """``run.trajectory[key]`` against t for each run, with its zero line (h̃ and V)."""
    runs = _check_runs(runs)
    figure = _figure(*size)
    ax = figure.add_subplot()
    for run, label, colour in zip(runs, _labels(runs), _colours(runs), strict=True):
        ax.plot(run.trajectory["t"], run.trajectory[key], color=colour, linewidth=1.5, label=label)
    _zero_line(ax, zero_label)
    _time_axis(ax, runs)
    ax.set_ylim(*_limits([run.trajectory[key] for run in runs], include_zero=True))
    ax.set_xlabel("time t [s]")
    ax.set_ylabel(ylabel)
    ax.set_title(_title(title, runs))
    ax.legend(loc="best")
    return figure


# --- figures --------------------------------------------------------------------------------
def h_figure(
    runs: Sequence[AnyRun], width_px: int = 1200, height_px: int = 600, dpi: float = 100
) -> Figure:
    """h̃(t) = V + τ_d V̇ (Eq. 8) [m] with its zero line (Figs. 7/11).

    Each run's line is ``run.trajectory["h"]`` against ``run.trajectory["t"]``, exactly (its
    Line2D's label is :func:`run_label`).

    Args:
        runs: One run, or two to compare.
        width_px: Figure width [px].
        height_px: Figure height [px].
        dpi: Dots per inch of the PNG.
    """
    return _zero_crossing_figure(
        runs,
        "h",
        ylabel=r"barrier $\tilde{h} = V + \tau_d \dot V$ [m]",
        title=r"Barrier $\tilde{h}(t)$",
        zero_label=r"$\tilde{h} = 0$ (safe set boundary)",
        size=(width_px, height_px, dpi),
    )


def V_figure(
    runs: Sequence[AnyRun], width_px: int = 1200, height_px: int = 600, dpi: float = 100
) -> Figure:
    """V(t) = ‖p − y_o‖ − δ_o [m], the tip's distance to the obstacle's surface (Eq. 9's V); for
    an env run, the ground truth min over every robot–obstacle pair.

    Args:
        runs: One run, or two to compare.
        width_px: Figure width [px].
        height_px: Figure height [px].
        dpi: Dots per inch of the PNG.
    """
    return _zero_crossing_figure(
        runs,
        "V",
        ylabel="distance to obstacle surface V [m]",
        title="Distance to the obstacle V(t)",
        zero_label="V = 0 (obstacle surface)",
        size=(width_px, height_px, dpi),
    )


def q_figure(
    runs: Sequence[AnyRun], width_px: int = 1200, height_px: int = 600, dpi: float = 100
) -> Figure:
    """Joint angles q₁(t), q₂(t) [rad] and the reference r (Figs. 5/9).

    Args:
        runs: One run, or two to compare.
        width_px: Figure width [px].
        height_px: Figure height [px].
        dpi: Dots per inch of the PNG.
    """
    runs = _paper_runs(runs, "q")
    figure = _figure(width_px, height_px, dpi)
    axes = figure.subplots(2, 1, sharex=True)
    for joint, ax in enumerate(axes):
        for run, label, colour in zip(runs, _labels(runs), _colours(runs), strict=True):
            ax.plot(run.trajectory["t"], run.trajectory["q"][:, joint], color=colour, label=label)
        references = sorted({float(run.scenario.reference[joint]) for run in runs})
        for k, r in enumerate(references):
            ax.axhline(
                r,
                color="black",
                linestyle="--",
                linewidth=1.0,
                label=f"reference $r_{joint + 1}$" if k == 0 else "_reference",
            )
        _time_axis(ax, runs)
        ax.set_ylabel(f"$q_{joint + 1}$ [rad]")
        ax.legend(loc="best", fontsize="small")
    axes[-1].set_xlabel("time t [s]")
    axes[0].set_title(_title("Joint angles q(t)", runs))
    return figure


def torque_figure(
    runs: Sequence[AnyRun], width_px: int = 1200, height_px: int = 600, dpi: float = 100
) -> Figure:
    """Joint torques τ(t) = gear·u [N·m]: applied (solid) and nominal PD (dashed) (Figs. 6/10).

    Without the filter the applied torque is the nominal one, so only one line is drawn.

    Args:
        runs: One run, or two to compare.
        width_px: Figure width [px].
        height_px: Figure height [px].
        dpi: Dots per inch of the PNG.
    """
    runs = _paper_runs(runs, "torque")
    figure = _figure(width_px, height_px, dpi)
    axes = figure.subplots(2, 1, sharex=True)
    for joint, ax in enumerate(axes):
        for run, label, colour in zip(runs, _labels(runs), _colours(runs), strict=True):
            gear = float(run.env.params.gear)
            applied = gear * run.trajectory["u"][:, joint]
            nominal = gear * run.trajectory["u_nominal"][:, joint]
            words = ("nominal PD", "applied", "applied = PD")
            _applied_and_nominal(ax, run, applied, nominal, label, colour, words)
        ax.axhline(0.0, color="black", linewidth=0.8, label="_zero")
        _time_axis(ax, runs)
        ax.set_ylabel(rf"$\tau_{joint + 1}$ [N·m]")
        ax.legend(loc="best", fontsize="small")
    axes[-1].set_xlabel("time t [s]")
    axes[0].set_title(_title("Joint torques τ(t)", runs))
    return figure


def snapshot_rows(run: Run, count: int) -> NDArray[np.intp]:
    """Rows of ``count`` snapshots evenly spaced over the run, the first and last included (a run
    shorter than ``count`` rows repeats some)."""
    n = len(run.trajectory["t"])
    return np.rint(np.linspace(0, n - 1, count)).astype(np.intp)


def _limits(series: Sequence[Array], include_zero: bool = False) -> tuple[float, float]:
    low = min(float(np.min(s)) for s in series)
    high = max(float(np.max(s)) for s in series)
    if include_zero:
        low, high = min(low, 0.0), max(high, 0.0)
    pad = 0.05 * (high - low) if high > low else 0.1
    return low - pad, high + pad


def _arm_points(run: Run, q: Array) -> Array:
    """Base, elbow and tip [m] for joint angles ``q``. Shape (3, 2)."""
    l1, l2 = run.scenario.l1, run.scenario.l2
    return np.array([[0.0, 0.0], elbow_position(q, l1), forward_kinematics(q, l1, l2)])


def _strip_extent(runs: Sequence[Run], rows: Sequence[NDArray[np.intp]]) -> tuple[Array, Array]:
    points = [np.zeros((1, 2))]
    for run, r in zip(runs, rows, strict=True):
        points += [_arm_points(run, q) for q in run.trajectory["q"][r]]
        points.append(_arm_points(run, np.asarray(run.scenario.reference)))
        tips = forward_kinematics(
            run.trajectory["q"][: r[-1] + 1].T, run.scenario.l1, run.scenario.l2
        ).T
        points.append(tips)
        centre, radius = np.asarray(run.scenario.obstacle_center), run.scenario.obstacle_radius
        points.append(np.array([centre - radius, centre + radius]))
    stacked = np.vstack(points)
    return stacked.min(axis=0) - _MARGIN, stacked.max(axis=0) + _MARGIN


def _draw_snapshot(ax: Axes, run: Run, row: int) -> None:
    scenario = run.scenario
    ax.add_patch(
        Circle(
            scenario.obstacle_center,
            scenario.obstacle_radius,
            facecolor=_OBSTACLE_RGBA,
            edgecolor=_OBSTACLE_RGBA[:3],
            linewidth=1.0,
            zorder=1,
        )
    )
    ref = _arm_points(run, np.asarray(scenario.reference))
    ax.plot(
        ref[:, 0], ref[:, 1], color=_REFERENCE_RGBA, linewidth=3.0, solid_capstyle="round", zorder=2
    )
    tips = forward_kinematics(run.trajectory["q"][: row + 1 : 10].T, scenario.l1, scenario.l2)
    ax.plot(tips[0], tips[1], color=_TRAIL_COLOUR, linewidth=1.0, alpha=0.9, zorder=3)
    arm = _arm_points(run, run.trajectory["q"][row])
    ax.plot(arm[:, 0], arm[:, 1], color=_ARM_COLOUR, linewidth=2.5, zorder=4)
    ax.plot(arm[1:, 0], arm[1:, 1], "o", color="black", markersize=4, zorder=5)
    ax.plot([0.0], [0.0], "o", color="0.4", markersize=5, zorder=5)
    ax.set_title(f"t = {run.trajectory['t'][row]:.1f} s", fontsize="small")


def film_strip_figure(
    runs: Sequence[AnyRun], width_px: int = 1200, height_px: int = 600, dpi: float = 100
) -> Figure:
    """Snapshots of the arm over the run (Figs. 4/8): obstacle red, reference green, tip trail.

    One run: a 2 x 4 grid, read from the upper left to the lower right as in the paper. Two runs:
    one row of :data:`SNAPSHOTS_PER_RUN` snapshots per run, at the same times.

    Args:
        runs: One run, or two to compare.
        width_px: Figure width [px].
        height_px: Figure height [px].
        dpi: Dots per inch of the PNG.
    """
    runs = _paper_runs(runs, "film_strip")
    figure = _figure(width_px, height_px, dpi)
    if len(runs) == 1:
        n_rows, n_cols = SNAPSHOTS_ONE_RUN
        rows = [snapshot_rows(runs[0], n_rows * n_cols)]
        cells = [(runs[0], int(r)) for r in rows[0]]
    else:
        n_rows, n_cols = 2, SNAPSHOTS_PER_RUN
        rows = [snapshot_rows(run, n_cols) for run in runs]
        cells = [(run, int(r)) for run, rs in zip(runs, rows, strict=True) for r in rs]
    low, high = _strip_extent(runs, rows)
    # Widen the view to the cells' shape (about 15 % of the height goes to titles and legend),
    # so that equal axis scales leave little blank space.
    cell_aspect = (width_px / n_cols) / (0.85 * height_px / n_rows)
    span = high - low
    if span[0] < cell_aspect * span[1]:
        centre = 0.5 * (low[0] + high[0])
        low[0], high[0] = centre - 0.5 * cell_aspect * span[1], centre + 0.5 * cell_aspect * span[1]
    axes = figure.subplots(n_rows, n_cols, squeeze=False)
    for ax, (run, row) in zip(axes.flat, cells, strict=True):
        _draw_snapshot(ax, run, row)
        ax.set_xlim(low[0], high[0])
        ax.set_ylim(low[1], high[1])
        ax.set_aspect("equal", adjustable="box")
        ax.grid(True, alpha=0.3)
        ax.label_outer()
    for ax in axes[-1]:
        ax.set_xlabel("x [m]")
    labels = _labels(runs)
    for i, ax_row in enumerate(axes):
        prefix = f"{labels[i]}\n" if len(runs) == 2 else ""
        ax_row[0].set_ylabel(f"{prefix}y [m]")
    handles = [
        Circle((0, 0), 1, facecolor=_OBSTACLE_RGBA, edgecolor=_OBSTACLE_RGBA[:3]),
        Line2D([], [], color=_REFERENCE_RGBA, linewidth=3.0),
        Line2D([], [], color=_ARM_COLOUR, linewidth=2.5),
        Line2D([], [], color=_TRAIL_COLOUR, linewidth=1.0),
    ]
    names = ["obstacle", "reference r", "arm", "tip path"]
    figure.legend(handles, names, loc="outside lower center", ncols=4, fontsize="small")
    figure.suptitle(_title("Arm motion", runs))
    return figure


def ctrl_figure(
    runs: Sequence[AnyRun], width_px: int = 1200, height_px: int = 600, dpi: float = 100
) -> Figure:
    """u(t) applied (solid) and û(t) nominal (dashed) per actuator, one small panel each, in the
    model's ctrl units (an env run's action). Without the filter u = û: one line.

    Args:
        runs: One run, or two to compare (of the same model).
        width_px: Figure width [px].
        height_px: Figure height [px].
        dpi: Dots per inch of the PNG.
    """
    runs = _check_runs(runs)
    figure = _figure(width_px, height_px, dpi)
    model = runs[0].env.model
    nu = int(runs[0].trajectory["u"].shape[1])
    if any(run.trajectory["u"].shape[1] != nu for run in runs):
        raise InvalidParameterError("runs to compare must have the same actuators")
    n_cols = max(1, min(nu, _CTRL_COLUMNS))
    n_rows = max(1, math.ceil(nu / n_cols))
    axes = figure.subplots(n_rows, n_cols, squeeze=False, sharex=True)
    for a, ax in enumerate(axes.flat):
        if a >= nu:
            ax.set_visible(False)
            continue
        for run, label, colour in zip(runs, _labels(runs), _colours(runs), strict=True):
            applied, nominal = run.trajectory["u"][:, a], run.trajectory["u_nominal"][:, a]
            words = ("nominal û", "applied u", "u = û")
            _applied_and_nominal(ax, run, applied, nominal, label, colour, words)
        _time_axis(ax, runs)
        name = model.actuator(a).name if a < model.nu else ""
        ax.set_title(name or f"actuator {a}", fontsize="small")
        ax.tick_params(labelsize="small")
        if a % n_cols == 0:
            ax.set_ylabel("ctrl u")
        if a + n_cols >= nu:  # nothing below it: its own time axis
            ax.set_xlabel("time t [s]")
            ax.xaxis.set_tick_params(labelbottom=True)
    handles, names = axes.flat[0].get_legend_handles_labels()
    figure.legend(handles, names, loc="outside lower center", ncols=4, fontsize="small")
    figure.suptitle(_title("Actions u(t), applied and nominal", runs))
    return figure


FIGURES: dict[str, Callable[..., Figure]] = {
    "film_strip": film_strip_figure,
    "q": q_figure,
    "torque": torque_figure,
    "h": h_figure,
    "V": V_figure,
}
"""Builder of each figure of :func:`write_figures` for paper runs, by name."""

ENV_FIGURES: dict[str, Callable[..., Figure]] = {
    "ctrl": ctrl_figure,
    "h": h_figure,
    "V": V_figure,
}
"""Builder of each figure of :func:`write_figures` for env runs, by name."""


def write_figures(
    runs: Sequence[AnyRun],
    out_dir: str | Path,
    width_px: int = 1200,
    height_px: int = 600,
    dpi: float = 100,
) -> dict[str, Path]:
    """Write ``film_strip.png``, ``q.png``, ``torque.png``, ``h.png`` and ``V.png`` (paper runs),
    or ``ctrl.png``, ``h.png`` and ``V.png`` (env runs).

    Args:
        runs: One run, or two runs (e.g. unfiltered and filtered) drawn on the same axes; both
            paper runs or both env runs.
        out_dir: Folder for the PNGs (made if missing).
        width_px: Width of every PNG [px].
        height_px: Height of every PNG [px].
        dpi: Dots per inch recorded in the PNGs (text scales with it).

    Returns:
        Path of each figure by name (:data:`FIGURE_NAMES` or :data:`ENV_FIGURE_NAMES`).

    Raises:
        InvalidParameterError: Not 1 or 2 runs, a paper run with an env run, a size outside
            [MIN_PIXELS, MAX_PIXELS] or dpi <= 0.
    """
    runs = _check_runs(runs)
    kinds = {_is_env_run(run) for run in runs}
    if len(kinds) > 1:
        raise InvalidParameterError("runs to compare must both be paper runs or both env runs")
    builders = ENV_FIGURES if kinds == {True} else FIGURES
    _check_pixels("width_px", width_px)
    _check_pixels("height_px", height_px)
    _check_dpi(dpi)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    for name, build in builders.items():
        figure = build(runs, width_px=width_px, height_px=height_px, dpi=dpi)
        path = out / f"{name}.png"
        figure.savefig(path, dpi=dpi)
        paths[name] = path
    return paths
