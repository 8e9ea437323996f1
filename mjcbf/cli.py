"""``mjcbf``: the command line (``mjcbf simulate | compare | demo | bench``)."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from mjcbf.bench import BENCHMARKS
from mjcbf.envs.scenarios import SCENARIOS
from mjcbf.errors import MjcbfError

if TYPE_CHECKING:
    from mjcbf.simulate import Run, RunConfig


def _positive_float(text: str) -> float:
    value = float(text)
    if not value > 0.0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def _add_run_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", choices=sorted(SCENARIOS), default="paper")
    p.add_argument("--out", type=Path, default=None, help="output folder (default out/<scenario>)")
    p.add_argument("--duration", type=_positive_float, default=None, help="simulated time [s]")
    p.add_argument("--time-headway", type=_positive_float, default=1.8, help="τ_d [s]")
    p.add_argument("--alpha", type=_positive_float, default=1.0, help="γ of α(h̃) = γ h̃ [1/s]")
    p.add_argument(
        "--discretization",
        choices=("sampled", "continuous"),
        default="sampled",
        help="sampled: the CBF on MuJoCo's next state (default); continuous: the paper as printed",
    )
    p.add_argument(
        "--backup",
        choices=("none", "brake"),
        default="none",
        help="the braking shield that keeps the filter feasible under torque limits "
        "(default none: the paper's PD never nears the limits)",
    )
    p.add_argument("--no-video", action="store_true", help="do not render video.mp4")
    p.add_argument("--no-plots", action="store_true", help="do not draw figures/*.png")
    p.add_argument("--width", type=int, default=640, help="video width [px] (even)")
    p.add_argument("--height", type=int, default=480, help="video height [px] (even)")
    p.add_argument("--fps", type=int, default=30, help="video frames per second")
    p.add_argument("--quality", action="store_true", help="render with shadows and MSAA")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mjcbf", description="Time-headway CBF safety filter for MuJoCo robots."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    sim = sub.add_parser("simulate", help="run a paper scenario with (default) or without the CBF")
    _add_run_options(sim)
    sim.add_argument("--no-filter", action="store_true", help="nominal PD control only")
    cmp_ = sub.add_parser("compare", help="run a scenario without and with the CBF, side by side")
    _add_run_options(cmp_)
    bench = sub.add_parser("bench", help="the violation and speed benchmarks")
    bench_sub = bench.add_subparsers(dest="benchmark", required=True)
    for name in BENCHMARKS:
        module = importlib.import_module(f"mjcbf.bench.{name}")
        summary = (module.__doc__ or name).splitlines()[0]
        module.add_arguments(bench_sub.add_parser(name, help=summary))
    demo = sub.add_parser("demo", help="compare both paper scenarios into --out (make demo)")
    demo.add_argument("--out", type=Path, default=Path("out"))
    demo.add_argument("--quiet", action="store_true")
    demo.add_argument("--duration", type=_positive_float, default=None, help="simulated time [s]")
    return parser


def _config(args: argparse.Namespace, filtered: bool) -> RunConfig:

    from mjcbf.simulate import RunConfig

    return RunConfig(
        scenario=args.scenario,
        filtered=filtered,
        duration=args.duration,
        time_headway=args.time_headway,
        alpha=args.alpha,
        discretization=args.discretization,
        backup=args.backup,
    )


def _media(args: argparse.Namespace, runs: list[Run], out: Path) -> list[Path]:
    """Video and figures for one run, or the side-by-side pair (unfiltered, filtered)."""
    written: list[Path] = []
    if not args.no_video:
        from mjcbf.viz import video

        kwargs = {"fps": args.fps, "width": args.width, "height": args.height}
        kwargs |= {"quality": args.quality, "progress": not args.quiet}
        if len(runs) == 1:
            written.append(video.write_video(runs[0], out / "video.mp4", **kwargs))
        else:
            written.append(
                video.write_comparison_video(runs[0], runs[1], out / "video.mp4", **kwargs)
            )
    if not args.no_plots:
        from mjcbf.viz import figures

        written.extend(figures.write_figures(runs, out / "figures").values())
    return written


def simulate(args: argparse.Namespace) -> int:
    from mjcbf.simulate import run_scenario, save_run

    out = args.out or Path("out") / args.scenario
    run = run_scenario(_config(args, not args.no_filter), progress=not args.quiet)
    save_run(run, out)
    files = _media(args, [run], out)
    _report([run], [out / "summary.json", out / "trajectory.npz", *files])
    return 0


def _report(runs: list[Run], paths: list[Path]) -> None:
    for run in runs:
        s = run.summary
        print(
            f"{s['scenario']} {'filtered' if s['filter'] else 'unfiltered'}: "
            f"min V = {s['min_V']:.6g} m, min h̃ = {s['min_h']:.6g} m, "
            f"violation steps = {s['violation_steps']} of {s['steps']}"
        )
    for path in paths:
        print(f"  wrote {path}")


def compare(args: argparse.Namespace) -> int:
    from mjcbf.simulate import run_scenario, save_run

    out = args.out or Path("out") / args.scenario
    runs = []
    for filtered, name in ((False, "unfiltered"), (True, "filtered")):
        run = run_scenario(_config(args, filtered), progress=not args.quiet)
        save_run(run, out / name)
        runs.append(run)
    files = _media(args, runs, out)
    _report(runs, [out / "unfiltered", out / "filtered", *files])
    return 0


DEMO_SCENARIOS = ("paper", "paper-vertical")


def _compare_quietly(argv: list[str]) -> int:
    """One demo scenario in a worker process (no progress bars: the parent shows one)."""
    return compare(build_parser().parse_args([*argv, "--quiet"]))


def demo(args: argparse.Namespace) -> int:
    """``mjcbf compare`` for both paper scenarios, one process each (two cores, half the time)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from tqdm import tqdm

    duration = [] if args.duration is None else ["--duration", str(args.duration)]
    jobs = [
        ["compare", "--scenario", s, "--out", str(args.out / s), *duration] for s in DEMO_SCENARIOS
    ]
    context = multiprocessing.get_context("spawn")  # no GL or MuJoCo state crosses a fork
    with ProcessPoolExecutor(max_workers=len(jobs), mp_context=context) as pool:
        futures = [pool.submit(_compare_quietly, job) for job in jobs]
        done = as_completed(futures)
        for future in tqdm(done, total=len(jobs), desc="demo scenarios", disable=args.quiet):
            if future.result() != 0:
                return 1
    print(f"demo outputs are under {args.out}/")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    import mjcbf.viz.gl  # noqa: F401  (choose the headless GL backend before mujoco loads)

    args = build_parser().parse_args(argv)
    try:
        if args.command == "bench":
            return int(importlib.import_module(f"mjcbf.bench.{args.benchmark}").run(args))
        return {"simulate": simulate, "compare": compare, "demo": demo}[args.command](args)
    except MjcbfError as err:
        print(f"mjcbf: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
