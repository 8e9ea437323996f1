"""``mjcbf``: the command line (``mjcbf simulate | compare | demo | bench``)."""

from __future__ import annotations

# First, before anything imports mujoco (which reads MUJOCO_GL once, at its import): set
# MUJOCO_GL to egl, else osmesa, unless the user did. A user's value that cannot render (e.g.
# MUJOCO_GL=disable) leaves every command that does not render working: rendering raises the
# same RenderingUnavailableError later, a one-line error. Only a value with which mujoco cannot
# be imported at all ends the command here, with that line and exit status 2.
import sys

from mjcbf.errors import RenderingUnavailableError

try:
    import mjcbf.viz.gl  # noqa: F401
except RenderingUnavailableError as _gl_error:
    try:
        import mujoco  # noqa: F401
    except Exception:  # mujoco itself rejects the value (RuntimeError): nothing can run
        sys.stderr.write(f"mjcbf: error: {_gl_error}\n")
        raise SystemExit(2) from None

# isort: split
import argparse
import importlib
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, NoReturn

from mjcbf.bench import BENCHMARKS
from mjcbf.bench.options import add_quiet, check_out, nonnegative_int, positive_float
from mjcbf.envs.scenarios import SCENARIOS
from mjcbf.errors import InvalidParameterError, MjcbfError

if TYPE_CHECKING:
    from mjcbf.simulate import AnyRun, EnvConfig, RunConfig

POLICIES = ("adversarial", "random")  # mjcbf.simulate.POLICIES (not imported: it loads mujoco)
DEMO_SCENARIOS = ("paper", "paper-vertical")
"""The scenarios of ``mjcbf demo``, each compared into ``OUT/<scenario>``."""


class Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose usage errors are one line on stderr, ``mjcbf: error: ...``
    with exit status 2, like the errors the commands raise (``--help`` shows the usage)."""

    def error(self, message: str) -> NoReturn:
        """Print ``message`` as one line naming the command's ``--help``, and exit 2."""
        self.exit(2, f"mjcbf: error: {' '.join(message.split())} (see {self.prog} --help)\n")


ENV_ONLY = ("robot", "point", "obstacle", "policy", "seed")
"""Options of an ``--env`` run that the paper's scenarios (fixed arm, obstacle and PD) refuse."""


def _add_run_options(p: argparse.ArgumentParser) -> None:
    what = p.add_argument_group(
        "what to run", "a paper scenario (--scenario, the default) or any registered env (--env)"
    )
    what.add_argument(
        "--scenario", choices=sorted(SCENARIOS), default=None, help="a paper scenario (paper)"
    )
    what.add_argument(
        "--env", default=None, metavar="ID", help="a Gymnasium MuJoCo env id, e.g. mjcbf/Arm7-v0"
    )
    what.add_argument(
        "--robot", metavar="BODY", help="--env: keep every collision geom of BODY's subtree out"
    )
    what.add_argument("--point", metavar="SITE_OR_BODY", help="--env: or keep only this point out")
    what.add_argument(
        "--obstacle",
        action="append",
        metavar="GEOM",
        help="--env: a geom of the model to keep out of (repeatable)",
    )
    what.add_argument(
        "--policy",
        choices=POLICIES,
        default=None,
        help="--env: the nominal policy (default adversarial: position targets or torques that "
        "drive the robot into the first obstacle; random: uniform actions held 0.1 s)",
    )
    what.add_argument(
        "--seed", type=nonnegative_int, default=None, help="--env: reset and policy seed (0)"
    )
    p.add_argument("--out", type=Path, default=None, help="output folder (default out/<name>)")
    p.add_argument(
        "--duration",
        type=positive_float,
        default=None,
        help="simulated time [s], at least one control period (the paper: 60; --env: its episode)",
    )
    p.add_argument(
        "--time-headway", type=positive_float, default=None, help="τ_d [s] (1.8; --env: 0.2)"
    )
    p.add_argument(
        "--alpha", type=positive_float, default=None, help="γ of α(h̃) = γ h̃ [1/s] (1; --env: 10)"
    )
    p.add_argument(
        "--discretization",
        choices=("sampled", "continuous"),
        default="sampled",
        help="sampled: the CBF on MuJoCo's next state (default); continuous: the paper as printed",
    )
    p.add_argument(
        "--shield",
        choices=("off", "on"),
        default="off",
        help="the braking shield that keeps the filter feasible under torque limits "
        "(default off: the paper's PD never nears the limits; on costs milliseconds per step)",
    )
    p.add_argument("--no-video", action="store_true", help="do not render video.mp4")
    p.add_argument("--no-plots", action="store_true", help="do not draw figures/*.png")
    p.add_argument("--width", type=int, default=640, help="video width [px] (even, 16-4096)")
    p.add_argument("--height", type=int, default=480, help="video height [px] (even, 16-4096)")
    p.add_argument("--fps", type=int, default=30, help="video frames per second (>= 1)")
    p.add_argument("--quality", action="store_true", help="render with shadows and MSAA")
    add_quiet(p)
    p.add_argument(
        "--force", action="store_true", help="write into a non-empty --out (else refused)"
    )


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="mjcbf", description="Time-headway CBF safety filter for MuJoCo robots.")
    sub = parser.add_subparsers(dest="command", required=True)
    sim = sub.add_parser(
        "simulate", help="run a paper scenario or an env with (default) or without the CBF"
    )
    _add_run_options(sim)
    sim.add_argument("--no-filter", action="store_true", help="nominal control only")
    cmp_ = sub.add_parser(
        "compare", help="run a scenario or an env without and with the CBF, side by side"
    )
    _add_run_options(cmp_)
    bench = sub.add_parser("bench", help="the violation and speed benchmarks")
    bench_sub = bench.add_subparsers(dest="benchmark", required=True)
    for name in BENCHMARKS:
        module = importlib.import_module(f"mjcbf.bench.{name}")
        summary = (module.__doc__ or name).splitlines()[0]
        module.add_arguments(bench_sub.add_parser(name, help=summary))
    demo = sub.add_parser("demo", help="compare both paper scenarios into --out (make demo)")
    demo.add_argument(
        "--out",
        type=Path,
        default=Path("out"),
        help=f"writes {' and '.join(f'OUT/{s}' for s in DEMO_SCENARIOS)} (default out)",
    )
    add_quiet(demo)
    demo.add_argument(
        "--duration",
        type=positive_float,
        default=None,
        help="simulated time [s], at least one control period (1 ms; default 60)",
    )
    demo.add_argument(
        "--force",
        action="store_true",
        help="write into non-empty OUT/<scenario> folders (else refused)",
    )
    return parser


def _check_mode(args: argparse.Namespace) -> None:
    """--scenario or --env, with the options each takes (one-line errors, exit code 2)."""
    if args.scenario is not None and args.env is not None:
        raise InvalidParameterError("--scenario and --env are mutually exclusive: give one")
    given = [f"--{name}" for name in ENV_ONLY if getattr(args, name) is not None]
    if args.env is None:
        if given:
            verb = "needs" if len(given) == 1 else "need"
            raise InvalidParameterError(
                f"{', '.join(given)} {verb} --env (the paper's scenarios fix the arm, the "
                "obstacle and the PD controller)"
            )
        args.scenario = args.scenario or "paper"
        return
    if (args.robot is None) == (args.point is None):
        raise InvalidParameterError(
            "--env needs the robot: --robot BODY (its subtree's collision geoms) or --point "
            "SITE_OR_BODY, exactly one"
        )
    if not args.obstacle:
        raise InvalidParameterError("--env needs at least one --obstacle GEOM")


def _config(args: argparse.Namespace, filtered: bool) -> RunConfig | EnvConfig:
    from mjcbf.simulate import ENV_ALPHA, ENV_TIME_HEADWAY, EnvConfig, RunConfig

    if args.env is not None:
        return EnvConfig(
            env_id=args.env,
            obstacles=tuple(args.obstacle),
            robot=args.robot,
            point=args.point,
            filtered=filtered,
            duration=args.duration,
            time_headway=ENV_TIME_HEADWAY if args.time_headway is None else args.time_headway,
            alpha=ENV_ALPHA if args.alpha is None else args.alpha,
            discretization=args.discretization,
            shield=args.shield,
            policy=args.policy or "adversarial",
            seed=0 if args.seed is None else args.seed,
        )
    return RunConfig(
        scenario=args.scenario,
        filtered=filtered,
        duration=args.duration,
        time_headway=1.8 if args.time_headway is None else args.time_headway,
        alpha=1.0 if args.alpha is None else args.alpha,
        discretization=args.discretization,
        shield=args.shield,
    )


def _run(args: argparse.Namespace, filtered: bool) -> AnyRun:
    from mjcbf.simulate import EnvConfig, run_env, run_scenario

    config = _config(args, filtered)
    if isinstance(config, EnvConfig):
        return run_env(config, progress=not args.quiet)
    return run_scenario(config, progress=not args.quiet)


def _out(args: argparse.Namespace) -> Path:
    """The output folder (default ``out/<scenario or env>``), checked by
    :func:`mjcbf.bench.options.check_out` before anything is simulated: a file, a non-empty
    folder without ``--force`` or one that cannot be made is refused (nothing is lost)."""
    if args.out is not None:
        out = Path(args.out)
    else:
        out = Path("out") / (args.scenario if args.env is None else args.env.replace("/", "-"))
    return check_out(out, args.force)


def _check_video(args: argparse.Namespace) -> None:
    """``--width``, ``--height`` and ``--fps`` as the video checks them, before anything is
    simulated (the options are the arguments of :func:`mjcbf.viz.video.write_video` of the same
    names, so its messages name the option with ``--`` put in front); none with --no-video."""
    if getattr(args, "no_video", False):
        return
    from mjcbf.viz import video

    try:
        video.check_frame_size(args.width, args.height)
        video.check_fps(args.fps)
    except InvalidParameterError as err:
        raise InvalidParameterError(f"--{err}") from None


def _check(args: argparse.Namespace) -> Path:
    """Every check of ``simulate`` and ``compare`` that needs no simulation; the output folder."""
    _check_mode(args)
    _check_video(args)
    return _out(args)


def _media(args: argparse.Namespace, runs: list[AnyRun], out: Path) -> list[Path]:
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
    from mjcbf.simulate import save_run

    out = _check(args)
    run = _run(args, not args.no_filter)
    save_run(run, out)
    files = _media(args, [run], out)
    _print(args, _report([run], [out / "summary.json", out / "trajectory.npz", *files]))
    return 0


def _report(runs: list[AnyRun], paths: list[Path]) -> list[str]:
    """The results of the runs and the files written, as lines (printed once the bars close)."""
    lines = []
    for run in runs:
        s = run.summary
        lines.append(
            f"{run.name} {'filtered' if s['filter'] else 'unfiltered'}: "
            f"min V = {s['min_V']:.6g} m, min h̃ = {s['min_h']:.6g} m, "
            f"violation steps = {s['violation_steps']} of {s['steps']}"
        )
    return lines + [f"  wrote {path}" for path in paths]


def _print(args: argparse.Namespace, lines: list[str]) -> None:
    """Print a command's result lines on stdout, unless ``--quiet``."""
    if not args.quiet:
        print("\n".join(lines))


def compare(args: argparse.Namespace) -> int:
    _print(args, _compared(args))
    return 0


def _compared(args: argparse.Namespace) -> list[str]:
    """``mjcbf compare``: run, write, and return the report's lines."""
    from mjcbf.simulate import save_run

    out = _check(args)
    filtered = _run(args, True)  # first: it refuses a bad filter configuration at once
    runs = [_run(args, False), filtered]  # both before anything is written
    for run, name in zip(runs, ("unfiltered", "filtered"), strict=True):
        save_run(run, out / name)
    files = _media(args, runs, out)
    return _report(runs, [out / "unfiltered", out / "filtered", *files])


def _compare_quietly(argv: list[str]) -> list[str]:
    """One demo scenario in a worker process, without progress bars (the parent shows one) and
    without printing: its report's lines go back to the parent, which writes them above its bar."""
    return _compared(build_parser().parse_args([*argv, "--quiet"]))


def demo(args: argparse.Namespace) -> int:
    """``mjcbf compare`` for both paper scenarios, one process each (two cores, half the time),
    into ``OUT/<scenario>``; a non-empty one is refused unless ``--force``, before anything runs
    (other files in ``OUT`` are never touched)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from tqdm import tqdm

    check_out(args.out, args.force, parts=DEMO_SCENARIOS)
    duration = [] if args.duration is None else ["--duration", repr(args.duration)]
    jobs = [
        ["compare", "--scenario", s, "--out", str(args.out / s), "--force", *duration]
        for s in DEMO_SCENARIOS
    ]
    for job in jobs:  # the workers' checks, here: a refusal comes before either one starts
        _check(build_parser().parse_args(job))
    context = multiprocessing.get_context("spawn")  # no GL or MuJoCo state crosses a fork
    with ProcessPoolExecutor(max_workers=len(jobs), mp_context=context) as pool:
        futures = [pool.submit(_compare_quietly, job) for job in jobs]
        with tqdm(
            total=len(jobs), desc="demo scenarios", unit="scenario", disable=args.quiet
        ) as bar:
            for future in as_completed(futures):
                lines = future.result()
                if not args.quiet:
                    bar.write("\n".join(lines))  # above the bar, never on its line
                bar.update()
    _print(args, [f"demo outputs are under {args.out}/"])  # the bar is closed
    return 0


def main(argv: Sequence[str] | None = None) -> int:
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
