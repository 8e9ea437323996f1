"""Time per call of the CBF filter against its MuJoCo floor, other QP solvers and cbfpy.

Everything runs side by side in one process. The filter cases run on the paper's 2-link arm
(``mjcbf.envs.build_model``: gear 100, ctrlrange [-1, 1], g = 0) at one state where the
constraint is active (the tip 0.38 m from the obstacle (0, -2) of radius 0.2 m, moving towards
it, the nominal ctrl pushing into it); the env-step cases on ``mjcbf/TwoLinkArm-v0`` and
``mjcbf/Arm7-v0`` (``mjcbf.bench.envstep``).
Each case is a zero-argument callable timed with ``time.perf_counter_ns`` around every call
[ns, reported in µs], after a warm-up, in ``--rounds`` interleaved rounds (so that a load change on
a shared machine hits every case alike), with the garbage collector off while a round is timed (as
``timeit`` does). Ratios are computed from the medians of this one run.

Problems (all with τ_d = 1.8 s and α(h̃) = 1 s⁻¹ · h̃, continuous discretization unless stated):
``P1`` one sphere, no ctrl bounds (the exact projection); ``P2`` one sphere and the ctrl box (the
exact one-row-with-box solution); ``P8`` eight spheres and the ctrl box (two rows active at the
answer, three violated by the nominal ctrl; the compiled active-set QP of
``mjcbf.safety.activeset``).

Peers (qpsolvers, cvxpy, cbfpy) solve the same QP; they are our own tooling and live outside the
package, in the repository's ``benchmarks/speed_peers.py``, which this module loads when it is
there (``load_peers``); without it they are skipped with the reason recorded in
``results.json``. The env-step cases time ``env.step`` raw and wrapped, and
``vector_throughput`` the async ``gymnasium.make_vec`` with 1 and 2 workers, in alternating
rounds (both in ``mjcbf.bench.envstep``, which also counts the physics steps of the wrapper's
own simulations: what those simulations alone would cost).
"""

from __future__ import annotations

import argparse
import copy
import gc
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
from numpy.typing import NDArray

from mjcbf import ARM7_ENV_ID
from mjcbf.bench import envstep, files, machine
from mjcbf.bench.options import (
    add_output_options,
    add_quiet,
    output_folder,
    positive_float,
    positive_int,
)

Array = NDArray[np.float64]

SCHEMA = "mjcbf.bench.speed/2"  # 2: vector's seconds_per_n per worker count, its rounds
AGREEMENT_TOL = 1e-5  # [ctrl units] a peer agrees with us when max |u_peer − u_ours| ≤ this
TAU_D = 1.8  # time headway τ_d [s]
ALPHA = 1.0  # γ of α(h̃) = γ h̃ [1/s]

# The benchmark state: tip ≈ (-0.569, -1.900) m, V ≈ 0.378 m, h̃ ≈ 0.112 m, moving towards the
# obstacle; the nominal ctrl pushes further in, so the filter must correct it.
Q0 = (-math.pi / 2 - 0.16, -math.pi / 12)  # [rad]
QD0 = (0.06, 0.03)  # [rad/s]
U_NOMINAL = (-0.97, 0.9)  # [ctrl units]; the unbounded answer leaves the box: the box binds in P2
PAPER_SPHERE = ((0.0, -2.0), 0.2)  # centre [m], radius [m]
EIGHT_SPHERES = (
    PAPER_SPHERE,
    ((-0.5, -2.18), 0.11),  # active at the answer
    ((-0.95, -1.6), 0.12),  # active at the answer
    ((-0.3, -1.45), 0.1),
    ((1.2, -1.2), 0.2),
    ((-1.4, 0.6), 0.25),
    ((1.0, 1.0), 0.3),
    ((0.3, 1.6), 0.2),
)
OSQP_PEER_SETTINGS = {"eps_abs": 1e-10, "eps_rel": 1e-10, "polishing": True, "max_iter": 20000}


# --- measurement -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Settings:
    """How much to measure.

    Attributes:
        calls: Timed calls per case when time allows.
        min_calls: Timed calls per case even when its time budget is spent.
        seconds_per_case: Time budget of the timed calls of one case, all rounds together [s].
        rounds: Interleaved rounds (each case runs calls/rounds calls per round).
        warmup: Untimed calls per case before the first round (and warmup/10 before each round).
        check_states: States on which each peer's answer is compared with ours.
        quick: The tiny mode of the test.
    """

    calls: int = 20000
    min_calls: int = 200
    seconds_per_case: float = 1.5
    rounds: int = 5
    warmup: int = 200
    check_states: int = 12
    quick: bool = False


@dataclass
class Case:
    """One timed callable and what it stands for.

    Attributes:
        key: Stable identifier (results.json).
        label: Human-readable name (table, plot).
        group: "mujoco", "ours", "peer" or "env".
        fn: The call timed.
        problem: "P1", "P2", "P8" or "" for cases that are no QP.
        info: Anything else worth recording (solver, tolerance, ...).
        before_round: Untimed set-up run before each round (e.g. an env reset).
        after_call: Untimed work after each call (e.g. the next action of an env-step case).
        samples: Call times [ns], filled by :func:`measure`.
        rounds: (untimed, timed) calls of each round, filled by :func:`measure`.
    """

    key: str
    label: str
    group: str
    fn: Callable[[], Any]
    problem: str = ""
    info: dict[str, Any] = field(default_factory=dict)
    before_round: Callable[[], Any] | None = None
    after_call: Callable[[], Any] | None = None
    samples: list[int] = field(default_factory=list)
    rounds: list[tuple[int, int]] = field(default_factory=list)


def _time_calls(
    fn: Callable[[], Any],
    n: int,
    deadline_ns: int,
    at_least: int,
    after: Callable[[], Any] | None = None,
) -> list[int]:
    """Time up to ``n`` calls of ``fn`` [ns each]; stop at ``deadline_ns`` after ``at_least``.
    ``after`` runs after each call, untimed (e.g. the policy of an env-step case)."""
    out: list[int] = []
    clock = time.perf_counter_ns
    enabled = gc.isenabled()
    gc.disable()
    try:
        for i in range(n):
            t0 = clock()
            fn()
            t1 = clock()
            out.append(t1 - t0)
            if after is not None:
                after()
            if i >= at_least and t1 > deadline_ns:
                break
    finally:
        if enabled:
            gc.enable()
    return out


def _noop() -> None:
    """The empty call whose time is the timing loop's own overhead."""


def measure(cases: Sequence[Case], settings: Settings, progress: bool = True) -> None:
    """Fill every case's ``samples``: warm-up, then ``settings.rounds`` interleaved rounds.

    ``progress``: a tqdm bar over the cases of the warm-up and of every round (with its ETA),
    updated between cases, never inside a timed call."""
    from tqdm import tqdm

    rounds = max(1, settings.rounds)
    per_round = max(1, math.ceil(settings.calls / rounds))
    min_per_round = max(1, math.ceil(settings.min_calls / rounds))
    budget_ns = int(settings.seconds_per_case / rounds * 1e9)
    total = (rounds + 1) * len(cases)
    with tqdm(total=total, desc="timing", unit="case", disable=not progress) as bar:
        bar.set_postfix_str("warm-up")
        for case in cases:
            if case.before_round is not None:
                case.before_round()
            _time_calls(
                case.fn, settings.warmup, time.perf_counter_ns() + budget_ns, 1, case.after_call
            )
            bar.update()
        for r in range(rounds):
            bar.set_postfix_str(f"round {r + 1}/{rounds}")
            for case in cases:
                if case.before_round is not None:
                    case.before_round()
                warm = _time_calls(
                    case.fn,
                    max(1, settings.warmup // 10),
                    time.perf_counter_ns(),
                    1,
                    case.after_call,
                )
                deadline = time.perf_counter_ns() + budget_ns
                timed = _time_calls(case.fn, per_round, deadline, min_per_round, case.after_call)
                case.samples.extend(timed)
                case.rounds.append((len(warm), len(timed)))
                bar.update()


def summarize(samples: Sequence[int]) -> dict[str, float | int]:
    """Median, p99, mean and min of call times [µs] and the number of calls."""
    us = np.asarray(samples, dtype=np.float64) / 1e3
    return {
        "median_us": float(np.median(us)),
        "p99_us": float(np.percentile(us, 99)),
        "mean_us": float(np.mean(us)),
        "min_us": float(np.min(us)),
        "calls": len(us),
    }


# --- the problem ------------------------------------------------------------------------------


def _spheres(spec: Sequence[tuple[tuple[float, float], float]]) -> list[Any]:
    from mjcbf.safety.barriers import Sphere

    return [Sphere(center=c, radius=r) for c, r in spec]


def state_data(
    model: mujoco.MjModel, q: Sequence[float] | Array, qd: Sequence[float] | Array
) -> mujoco.MjData:
    """A fresh ``MjData`` at (q [rad], q̇ [rad/s]), ``mj_forward``-ed."""
    data = mujoco.MjData(model)
    data.qpos[:] = q
    data.qvel[:] = qd
    mujoco.mj_forward(model, data)
    return data


@dataclass
class Problem:
    """One QP of the benchmark: the filter that builds and solves it, and its obstacles."""

    key: str
    label: str
    spheres: tuple[tuple[tuple[float, float], float], ...]
    bounded: bool
    cbf: Any  # CBFFilter


def make_problems(model: mujoco.MjModel) -> dict[str, Problem]:
    """P1 (one sphere, unbounded), P2 (one sphere + ctrl box), P8 (eight spheres + ctrl box)."""
    from mjcbf.safety.filter import CBFFilter

    # P1 is unbounded (ctrl_bounds=None), which needs actuators that MuJoCo does not clamp: the
    # same model with ctrllimited off (its data: state_data(problem.cbf.model, ...))
    free = copy.copy(model)
    free.actuator_ctrllimited[:] = 0

    def cbf(spec: tuple[tuple[tuple[float, float], float], ...], bounded: bool) -> Any:
        return CBFFilter(
            model if bounded else free,
            _spheres(spec),
            time_headway=TAU_D,
            alpha=ALPHA,
            ctrl_bounds="auto" if bounded else None,
            discretization="continuous",
        )

    one = (PAPER_SPHERE,)
    return {
        "P1": Problem("P1", "1 sphere", one, False, cbf(one, False)),
        "P2": Problem("P2", "1 sphere + ctrl limits", one, True, cbf(one, True)),
        "P8": Problem(
            "P8", "8 spheres + ctrl limits", EIGHT_SPHERES, True, cbf(EIGHT_SPHERES, True)
        ),
    }


def check_states(model: mujoco.MjModel, n: int) -> list[tuple[Array, Array, Array]]:
    """The benchmark state and ``n − 1`` perturbations of it: (q [rad], q̇ [rad/s], û)."""
    rng = np.random.default_rng(20240601)
    out = [(np.array(Q0), np.array(QD0), np.array(U_NOMINAL))]
    lo, hi = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
    for _ in range(max(0, n - 1)):
        q = np.array(Q0) + rng.uniform(-0.05, 0.05, 2)
        qd = np.array(QD0) + rng.uniform(-0.1, 0.1, 2)
        u = np.clip(np.array(U_NOMINAL) + rng.uniform(-0.3, 0.3, 2), lo, hi)
        out.append((q, qd, u))
    return out


# --- the cases --------------------------------------------------------------------------------


def mujoco_cases(model: mujoco.MjModel) -> list[Case]:
    """The floor (exactly the MuJoCo calls the filter makes) and, for orientation, its parts,
    ``mj_fullM``, ``mj_forward`` and one RK4 ``mj_step``."""
    from mjcbf.safety.dynamics import PointDynamics

    data = state_data(model, Q0, QD0)
    dyn = PointDynamics(model, "end_effector")
    nv, nu, sid, body = model.nv, model.nu, dyn.id, dyn.body
    jacp, jacdot = np.zeros((3, nv)), np.zeros((3, nv))
    rhs, sol, full = np.ones((nu + 1, nv)), np.zeros((nu + 1, nv)), np.zeros((nv, nv))
    point = data.site_xpos[sid]

    def floor() -> None:
        mujoco.mj_jacSite(model, data, jacp, None, sid)
        mujoco.mj_jacDot(model, data, jacdot, None, point, body)
        mujoco.mj_solveM(model, data, sol, rhs)

    step_data = state_data(model, Q0, QD0)

    def reset_step() -> None:
        step_data.qpos[:], step_data.qvel[:], step_data.time = Q0, QD0, 0.0
        mujoco.mj_forward(model, step_data)

    fwd_data = state_data(model, Q0, QD0)
    what = "mj_jacSite + mj_jacDot + mj_solveM (nu + 1 right-hand sides)"
    return [
        Case("floor", "MuJoCo floor: " + what, "mujoco", floor, info={"calls": what}),
        Case(
            "mj_jacSite",
            "  part: mj_jacSite",
            "mujoco",
            lambda: mujoco.mj_jacSite(model, data, jacp, None, sid),
        ),
        Case(
            "mj_jacDot",
            "  part: mj_jacDot",
            "mujoco",
            lambda: mujoco.mj_jacDot(model, data, jacdot, None, point, body),
        ),
        Case(
            "mj_solveM",
            "  part: mj_solveM",
            "mujoco",
            lambda: mujoco.mj_solveM(model, data, sol, rhs),
        ),
        Case("mj_fullM", "  alt.: mj_fullM", "mujoco", lambda: mujoco.mj_fullM(model, data, full)),
        Case(
            "mj_forward", "mj_forward (info)", "mujoco", lambda: mujoco.mj_forward(model, fwd_data)
        ),
        Case(
            "mj_step_rk4",
            "mj_step, RK4 (info)",
            "mujoco",
            lambda: mujoco.mj_step(model, step_data),
            before_round=reset_step,
        ),
    ]


def our_cases(model: mujoco.MjModel, problems: dict[str, Problem]) -> list[Case]:
    """Our filter on P1, P2, P8 (continuous), P2 and P8 sampled, and ``build_qp`` alone."""
    from mjcbf.safety.filter import CBFFilter

    u = np.array(U_NOMINAL)
    cases: list[Case] = []
    for key, problem in problems.items():
        data = state_data(problem.cbf.model, Q0, QD0)
        result = problem.cbf.filter(data, u)
        if not (result.active and result.feasible):
            raise RuntimeError(f"{key}: the benchmark state must be active and feasible: {result}")
        solver = result.solver
        cases.append(
            Case(
                f"filter_{key}",
                f"ours: filter, {problem.label} ({solver})",
                "ours",
                partial(problem.cbf.filter, data, u),
                problem=key,
                info={"solver": solver, "discretization": "continuous"},
            )
        )
    for key in ("P2", "P8"):
        problem = problems[key]
        sampled = CBFFilter(
            model,
            _spheres(problem.spheres),
            time_headway=TAU_D,
            alpha=ALPHA,
            ctrl_bounds="auto",
            discretization="sampled",
            shield="off",  # the shield's cost depends on the state: see the env-step cases
        )
        data = state_data(model, Q0, QD0)
        result = sampled.filter(data, u)
        cases.append(
            Case(
                f"filter_{key}_sampled",
                f"ours: filter, {problem.label}, sampled, no shield ({result.solver}) (info)",
                "ours",
                partial(sampled.filter, data, u),
                problem=key,
                info={"solver": result.solver, "discretization": "sampled", "shield": "off"},
            )
        )
    for key in ("P1", "P8"):
        problem = problems[key]
        data = state_data(problem.cbf.model, Q0, QD0)
        cases.append(
            Case(
                f"build_qp_{key}",
                f"ours: build_qp only, {problem.label} (info)",
                "ours",
                partial(problem.cbf.build_qp, data, u),
                problem=key,
            )
        )
    return cases


# --- ratios and targets -----------------------------------------------------------------------


@dataclass(frozen=True)
class Target:
    """``median(numerator) / median(denominator)`` compared with ``threshold`` by ``op``.

    With ``alternatives``, the numerator is the fastest (least median) measured of
    ``(numerator, *alternatives)``: "cbfpy's fastest backend" is found, not assumed.
    """

    key: str
    label: str
    numerator: str
    denominator: str
    op: str  # "<=" or ">="
    threshold: float
    official: bool = True  # one of the targets; else the same threshold, for information
    alternatives: tuple[str, ...] = ()


TARGETS = (
    Target(
        "one_sphere_vs_floor",
        "one-sphere filter <= 2x the MuJoCo floor",
        "filter_P1",
        "floor",
        "<=",
        2.0,
    ),
    Target(
        "one_sphere_box_vs_floor",
        "one sphere + ctrl limits <= 2x the floor",
        "filter_P2",
        "floor",
        "<=",
        2.0,
        official=False,
    ),
    Target(
        "eight_spheres_vs_floor",
        "8 spheres + limits <= 5x the floor",
        "filter_P8",
        "floor",
        "<=",
        5.0,
    ),
    Target(
        "wrapped_vs_raw_step",
        "wrapped step (sampled, no shield) <= 2x the raw step (issue 13)",
        "env_step_wrapped",
        "env_step_raw",
        "<=",
        2.0,
    ),
    Target(
        "wrapped_shield_vs_raw_step",
        "wrapped step (sampled + braking shield, the default) <= 3x the raw step (issue 13)",
        "env_step_wrapped_shield",
        "env_step_raw",
        "<=",
        3.0,
    ),
    Target(
        "wrapped_shield_vs_raw_step_random",
        "the same with random actions from random starts (an untrained RL policy) <= 3x",
        "env_step_wrapped_shield_random",
        "env_step_raw_random",
        "<=",
        3.0,
        official=False,
    ),
    Target(
        "arm7_wrapped_vs_raw_step",
        "Arm7-v0 wrapped step (whole body, the default) <= 5x the raw step (issue 13)",
        "env_step_arm7_wrapped",
        "env_step_arm7_raw",
        "<=",
        5.0,
    ),
    Target(
        "wrapped_continuous_vs_raw_step",
        "wrapped step (continuous) <= 1.3x the raw step (issue 13)",
        "env_step_wrapped_continuous",
        "env_step_raw",
        "<=",
        1.3,
    ),
    Target(
        "vs_cbfpy_fastest",
        ">= 3x faster than cbfpy's fastest backend, at its default tol 1e-3",
        "cbfpy_elastiqp_tol1e-03_P1",
        "filter_P1",
        ">=",
        3.0,
        alternatives=("cbfpy_qpax_tol1e-03_P1",),
    ),
    Target(
        "vs_cbfpy_fastest_1e-6",
        ">= 3x faster than cbfpy's fastest backend, at tol 1e-6",
        "cbfpy_elastiqp_tol1e-06_P1",
        "filter_P1",
        ">=",
        3.0,
        alternatives=("cbfpy_qpax_tol1e-06_P1",),
    ),
    Target(
        "vs_cbfpy_default",
        ">= 10x faster than cbfpy's default (qpax, tol 1e-3)",
        "cbfpy_qpax_tol1e-03_P1",
        "filter_P1",
        ">=",
        10.0,
    ),
    Target(
        "vs_cbfpy_default_1e-6",
        ">= 10x faster than cbfpy qpax at tol 1e-6",
        "cbfpy_qpax_tol1e-06_P1",
        "filter_P1",
        ">=",
        10.0,
        official=False,
    ),
    Target(
        "vs_qpsolvers_osqp",
        ">= 50x faster than qpsolvers+osqp rebuilt each call (1 sphere)",
        "qpsolvers_osqp_P1",
        "filter_P1",
        ">=",
        50.0,
    ),
    Target(
        "vs_qpsolvers_osqp_P8",
        ">= 50x faster than qpsolvers+osqp rebuilt each call (8 spheres + limits)",
        "qpsolvers_osqp_P8",
        "filter_P8",
        ">=",
        50.0,
        official=False,
    ),
)


def compute_ratios(medians: dict[str, float], cases: Sequence[Case]) -> list[dict[str, Any]]:
    """Every MuJoCo/ours case over the floor; every peer over our filter on the same problem
    (how many times faster we are); wrapped steps over the raw step."""
    out: list[dict[str, Any]] = []

    def add(kind: str, num: str, den: str) -> None:
        if num in medians and den in medians and medians[den] > 0.0:
            value = medians[num] / medians[den]
            out.append({"kind": kind, "numerator": num, "denominator": den, "value": value})

    for case in cases:
        if case.group in ("mujoco", "ours") and case.key != "floor" and "model" not in case.info:
            add("vs_floor", case.key, "floor")
        elif case.group == "peer":
            add("peer_over_ours", case.key, f"filter_{case.problem}")
        elif case.group == "env" and "raw" in case.info:
            # each wrapped step over the raw step of the same task and policy
            add("vs_raw_step", case.key, case.info["raw"])
    return out


def evaluate_targets(
    medians: dict[str, float], skipped: Sequence[dict[str, Any]], quick: bool = False
) -> list[dict[str, Any]]:
    """Each target's ratio and whether it is met (None with the reason when a side is missing)."""
    reasons = {s["key"]: s["reason"] for s in skipped}
    out: list[dict[str, Any]] = []
    for t in TARGETS:
        record: dict[str, Any] = {
            "key": t.key,
            "label": t.label,
            "numerator": t.numerator,
            "denominator": t.denominator,
            "op": t.op,
            "threshold": t.threshold,
            "official": t.official,
        }
        measured = [k for k in (t.numerator, *t.alternatives) if k in medians]
        if t.alternatives:
            record["candidates"] = [t.numerator, *t.alternatives]
        if measured and t.denominator in medians:
            numerator = min(measured, key=lambda k: medians[k])
            record["numerator"] = numerator
            value = medians[numerator] / medians[t.denominator]
            record["value"] = value
            record["met"] = value <= t.threshold if t.op == "<=" else value >= t.threshold
        else:
            missing = t.numerator if t.numerator not in medians else t.denominator
            record["value"] = None
            record["met"] = None
            why = " (--quick runs one cbfpy configuration)" if quick else ""
            fallback = reasons.get("peers", f"{missing} was not measured in this run{why}")
            record["reason"] = reasons.get(missing, fallback)  # "peers": all were skipped
        out.append(record)
    return out


# --- machine and output -----------------------------------------------------------------------


# the peers and solvers whose versions the speed results record (next to machine.PACKAGES)
PEER_PACKAGES = (
    "scipy",
    "osqp",
    "qpsolvers",
    "daqp",
    "quadprog",
    "cvxpy",
    "clarabel",
    "cbfpy",
    "jax",
    "jaxlib",
    "elastiqp",
    "qpax",
)


def _fmt(x: float | None) -> str:
    if x is None:
        return "–"
    return f"{x:.3g}" if x < 100 else f"{x:.0f}"


def _ratio_of(ratios: Sequence[dict[str, Any]], key: str) -> dict[str, Any] | None:
    return next((r for r in ratios if r["numerator"] == key), None)


def _ratio_text(r: dict[str, Any] | None) -> str:
    if r is None:
        return ""
    if r["kind"] == "peer_over_ours":
        return f"peer / ours = {r['value']:.3g}"
    if r["kind"] == "vs_raw_step":
        return f"{r['value']:.3g}x the raw step"
    return f"{r['value']:.3g}x the floor"


def _target_label(t: dict[str, Any]) -> str:
    """The target's label, "(info)" when it is not one of the issue's, and the chosen peer."""
    label = t["label"] + ("" if t["official"] else " (info)")
    if t.get("candidates") and t["value"] is not None:
        label += f" [fastest: {t['numerator']}]"
    return label


def _physics_lines(results: dict[str, Any]) -> list[str]:
    """The section on the physics steps of the wrapper's own simulations (``envstep``)."""
    physics = results.get("physics") or []
    if not physics:
        return []
    labels = {c["key"]: c["label"] for c in results["cases"]}
    lines = [
        "",
        "## What the wrapper's own simulations cost",
        "",
        "The default filter checks its answer on MuJoCo's own integrator: the sampled-data "
        "condition simulates the coming control period (once when û passes; nu + 1 times, or "
        "2 (nu + 1) after a re-linearization, while the filter acts), and the braking shield "
        "simulates braking to rest from the state the answer leads to (`docs/torque_limits.md`). "
        "Their `mj_step` physics steps n were counted (`mujoco.mj_step` wrapped) on an untimed "
        "pass that repeats each case's timed rounds (reset, untimed steps, as many steps as were "
        "timed), less those of the raw env under the same policy. Priced at the least time "
        "measured for one `mj_step` of the task's model, they give the ratio of mean times, "
        "1 + n · min(mj_step) / mean(raw step), of single-threaded code that ran these "
        "simulations and nothing else; next to it the measured mean(wrapped) / mean(raw step) "
        "(means: per-step times add up in the mean, not in the median).",
        "",
        "| case | physics steps per env step: wrapped (raw) | the wrapper's own, n | "
        "physics alone: mean / raw | measured: mean / raw |",
        "|---|---:|---:|---:|---:|",
    ]
    for p in physics:
        lines.append(
            f"| {labels[p['case']]} | {p['physics_steps_per_env_step']:.1f} "
            f"({p['raw_physics_steps_per_env_step']:.0f}) | "
            f"{p['filter_physics_steps_per_env_step']:.1f} | {p['physics_ratio']:.3g} | "
            f"{p['ratio']:.3g} |"
        )
    return lines


def render_markdown(results: dict[str, Any]) -> str:
    """results.md: the machine, the table of medians and ratios, the targets, agreement, skips."""
    m = results["machine"]
    s = results["settings"]
    lines = [
        "# Speed benchmark (`mjcbf bench speed`)",
        "",
        f"Run on {machine.describe(m)}.",
        "",
        f"Per case: up to {s['calls']} timed calls (at least {s['min_calls']}) within "
        f"{s['seconds_per_case']} s, in {s['rounds']} interleaved rounds after {s['warmup']} "
        f"warm-up calls; `time.perf_counter_ns` around each call, GC off while timing"
        + (" (**quick mode**)" if s["quick"] else "")
        + f"; an empty call measures {s['timer_overhead_median_us']:.3g} µs (not subtracted). "
        "Ratios are medians of this run over medians of this run.",
        "",
        "Problem: " + results["problem"]["description"],
        "",
        "| case | median [µs] | p99 [µs] | calls | ratio |",
        "|---|---:|---:|---:|---|",
    ]
    for c in results["cases"]:
        ratio = _ratio_text(_ratio_of(results["ratios"], c["key"]))
        cells = [
            c["label"].strip(),
            _fmt(c["median_us"]),
            _fmt(c["p99_us"]),
            str(c["calls"]),
            ratio,
        ]
        lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        "## Targets (benchmark goals, not tests)",
        "",
        "Ratio: median of ours over the reference for `<=` targets; median of the peer over ours "
        "(how many times faster we are) for `>=` targets.",
        "",
        "| target | ratio | met |",
        "|---|---:|---|",
    ]
    for t in results["targets"]:
        met = "–" if t["met"] is None else ("**met**" if t["met"] else "**not met**")
        label = _target_label(t)
        value = "–" if t["value"] is None else f"{t['value']:.3g}"
        extra = f" ({t['reason']})" if t.get("reason") else ""
        lines.append(f"| {label} | {value} | {met}{extra} |")
    vector = results.get("vector")
    if vector is not None:
        rates = vector["env_steps_per_s"]
        rounds = vector.get("ratio_per_round", [])
        spread = (
            f"; rounds {min(rounds):.3g}-{max(rounds):.3g}, median {np.median(rounds):.3g}"
            if rounds
            else ""
        )
        lines.append(
            f"| `{vector['label']}`: env steps/s of 2 workers / 1 ({rates['2']:.0f} / "
            f"{rates['1']:.0f}{spread}), >= {vector['target']:g} | "
            f"{vector['ratio_2_over_1']:.3g} | {'**met**' if vector['met'] else '**not met**'} |"
        )
    lines += _physics_lines(results)
    lines += [
        "",
        "## Agreement with our answer",
        "",
        f"max |u_peer − u_ours| over the check states [ctrl units]; tolerance {AGREEMENT_TOL:g}.",
        "",
        "| peer | states (active) | max abs diff | agrees |",
        "|---|---:|---:|---|",
    ]
    for a in results["agreement"]:
        lines.append(
            f"| {a['label']} | {a['states']} ({a['active_states']}) | {a['max_abs_diff']:.2e} | "
            f"{'yes' if a['agrees'] else '**no**'} |"
        )
    if results["skipped"]:
        lines += ["", "## Skipped", ""]
        lines += [f"- {x['label']}: {x['reason']}" for x in results["skipped"]]
    if results.get("notes"):
        lines += ["", "## Notes", ""]
        lines += [f"- {n}" for n in results["notes"]]
    return "\n".join(lines) + "\n"


def plot(results: dict[str, Any], path: Path) -> None:
    """Horizontal bars of the median time of every case [µs], p99 as a tick, log scale."""
    from matplotlib.figure import Figure  # an Agg canvas on save; pyplot's state untouched

    cases = results["cases"]
    colors = {"mujoco": "#7f7f7f", "ours": "#1f77b4", "peer": "#d62728", "env": "#2ca02c"}
    fig = Figure(figsize=(10, 0.32 * len(cases) + 1.5))
    ax = fig.subplots()
    y = np.arange(len(cases))[::-1]
    med = [c["median_us"] for c in cases]
    ax.barh(y, med, color=[colors[c["group"]] for c in cases])
    ax.plot([c["p99_us"] for c in cases], y, "k|", markersize=8, label="p99")
    ax.set_yticks(y, [c["label"].strip() for c in cases], fontsize=7)
    ax.set_xscale("log")
    ax.set_xlabel("time per call [µs] (bar: median, tick: p99)")
    floor = next((c["median_us"] for c in cases if c["key"] == "floor"), None)
    if floor:
        ax.axvline(floor, color="k", lw=0.8, ls="--", label="MuJoCo floor")
    m = results["machine"]
    ax.set_title(f"mjcbf bench speed: {m['cpu']}, {m['date_utc']}", fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    ax.grid(axis="x", which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def print_summary(results: dict[str, Any]) -> None:
    """The table of medians, p99 and ratios, then each target with met / not met."""
    print(f"{'case':<72} {'median µs':>10} {'p99 µs':>10} {'calls':>7}  ratio")
    for c in results["cases"]:
        ratio = _ratio_text(_ratio_of(results["ratios"], c["key"]))
        times = f"{c['median_us']:>10.2f} {c['p99_us']:>10.2f} {c['calls']:>7}"
        print(f"{c['label'][:72]:<72} {times}  {ratio}")
    print("\ntargets:")
    for t in results["targets"]:
        value = "   –  " if t["value"] is None else f"{t['value']:6.3g}"
        met = "skipped" if t["met"] is None else ("met" if t["met"] else "NOT MET")
        print(f"  {_target_label(t):<92} {value}  {met}")
    for p in results.get("physics") or []:
        print(
            f"  {p['case']}: {p['filter_physics_steps_per_env_step']:.1f} physics steps of the "
            f"wrapper's own per env step; physics alone {p['physics_ratio']:.3g}x the raw "
            f"step in the mean, measured {p['ratio']:.3g}x"
        )
    bad = [a for a in results["agreement"] if not a["agrees"]]
    for a in bad:
        diff = f"{a['max_abs_diff']:.2e} (> {AGREEMENT_TOL:g})"
        print(f"  note: {a['label']} differs from ours by {diff}")
    for x in results["skipped"]:
        print(f"  skipped {x['label']}: {x['reason']}")


# --- entry points -----------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``mjcbf bench speed``."""
    add_output_options(parser, "speed")
    parser.add_argument("--quick", action="store_true", help="tiny run (a few hundred calls)")
    parser.add_argument(
        "--calls", type=positive_int, default=None, help="timed calls per case (max)"
    )
    parser.add_argument(
        "--seconds-per-case", type=positive_float, default=None, help="time budget per case [s]"
    )
    parser.add_argument("--rounds", type=positive_int, default=None, help="interleaved rounds")
    parser.add_argument("--no-peers", action="store_true", help="skip qpsolvers, cvxpy, cbfpy")
    parser.add_argument("--no-plot", action="store_true", help="do not draw medians.png")
    add_quiet(parser)


def settings_from(args: argparse.Namespace) -> Settings:
    """The measurement settings: the defaults, the quick ones, then explicit options."""
    base = (
        Settings(
            calls=200,
            min_calls=20,
            seconds_per_case=0.06,
            rounds=2,
            warmup=10,
            check_states=2,
            quick=True,
        )
        if getattr(args, "quick", False)
        else Settings()
    )
    calls = getattr(args, "calls", None) or base.calls  # the options' types refuse 0
    seconds = getattr(args, "seconds_per_case", None) or base.seconds_per_case
    rounds = getattr(args, "rounds", None) or base.rounds
    return Settings(
        calls=calls,
        min_calls=min(base.min_calls, calls),
        seconds_per_case=seconds,
        rounds=rounds,
        warmup=base.warmup,
        check_states=base.check_states,
        quick=base.quick,
    )


PEERS_FILE = Path(__file__).resolve().parents[2] / "benchmarks" / "speed_peers.py"


def load_peers(path: Path = PEERS_FILE) -> tuple[Any, str]:
    """The peer comparison (``benchmarks/speed_peers.py`` of a checkout of the repository: our
    tooling, not part of the installed package) as a module, and ""; or (None, the reason) where
    this mjcbf has no such file next to it (installed from a wheel)."""
    import importlib.util

    if not path.is_file():
        return None, (
            f"the peer comparison is the repository's benchmarks/speed_peers.py, not installed "
            f"with mjcbf (none at {path}): run mjcbf bench speed from a checkout"
        )
    spec = importlib.util.spec_from_file_location("mjcbf_speed_peers", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up there
    try:
        spec.loader.exec_module(module)
    except Exception as err:  # a broken peer file is reported, not fatal
        del sys.modules[spec.name]
        return None, f"{path} failed to load: {type(err).__name__}: {err}"
    return module, ""


def run_benchmark(settings: Settings, peers: bool = True, progress: bool = True) -> dict[str, Any]:
    """Set up every case, measure them side by side, and return the results (JSON-ready)."""
    from mjcbf.envs import build_model

    t_start = time.perf_counter()
    machine_record = machine.machine_info(PEER_PACKAGES)
    model = build_model()
    problems = make_problems(model)
    if progress:
        print("setting up cases ...", file=sys.stderr, flush=True)
    step, reset = envstep.arm7_mj_step()
    arm7_step = Case(
        envstep.MJ_STEP_OF[ARM7_ENV_ID],
        "mj_step, Arm7-v0 (Euler 2 ms) (info)",
        "mujoco",
        step,
        info={"model": ARM7_ENV_ID},  # another model than the floor's: no ratio to it
        before_round=reset,
    )
    cases = [*mujoco_cases(model), arm7_step, *our_cases(model, problems)]
    agreement: list[dict[str, Any]] = []
    skipped: list[dict[str, Any]] = []
    peer_module, missing = load_peers() if peers else (None, "--no-peers")
    if peer_module is not None:
        peer_cases, agreement, skipped = peer_module.build_peers(model, problems, settings)
        cases += peer_cases
    else:
        skipped.append({"key": "peers", "label": "all peers", "reason": missing})
    built = envstep.env_cases()
    e_cases = [
        Case(
            c.key,
            c.label,
            "env",
            c.env.step,
            info=c.info,
            before_round=c.env.start_round,
            after_call=c.env.next_action,
        )
        for c in built
    ]
    cases += e_cases
    if progress:
        print(f"timing {len(cases)} cases ...", file=sys.stderr, flush=True)
    measure(cases, settings, progress)
    overhead = summarize(_time_calls(_noop, 20000, time.perf_counter_ns() + int(5e8), 1000))

    records: list[dict[str, Any]] = []
    for case in cases:
        records.append(
            {
                "key": case.key,
                "label": case.label,
                "group": case.group,
                "problem": case.problem,
                **summarize(case.samples),
                "info": case.info,
            }
        )
    medians = {r["key"]: r["median_us"] for r in records}
    for c, case in zip(built, e_cases, strict=True):
        record = next(r for r in records if r["key"] == case.key)
        record["info"]["steps_including_warmup"] = c.env.steps
        record["info"]["cost_steps"] = c.env.cost
        if c.env.wrapped:
            record["info"]["filter_active_fraction"] = c.env.active / max(1, c.env.steps)
    if progress:
        print("counting the env cases' physics steps ...", file=sys.stderr, flush=True)
    counts = {
        case.key: envstep.count_like_timing(c.env, case.rounds)
        for c, case in zip(built, e_cases, strict=True)
    }
    for record in records:
        if record["key"] in counts:
            record["info"]["physics_steps_per_env_step"] = counts[record["key"]]
    if progress:
        print("timing make_vec(async) with 1 and 2 workers ...", file=sys.stderr, flush=True)
    vector = envstep.vector_throughput(40 if settings.quick else envstep.VECTOR_STEPS)
    answers = {}
    for key, problem in problems.items():
        data = state_data(problem.cbf.model, Q0, QD0)
        res = problem.cbf.filter(data, np.array(U_NOMINAL))
        qp, _ = problem.cbf.build_qp(data, np.array(U_NOMINAL))
        norms = np.linalg.norm(qp.L, axis=1)
        active_rows = int(np.sum(np.abs(qp.L @ res.u - qp.b) <= 1e-7 * norms))
        answers[key] = {
            "label": problem.label,
            "spheres": [{"center": list(c), "radius": r} for c, r in problem.spheres],
            "ctrl_bounds": problem.bounded,
            "u": res.u.tolist(),
            "solver": res.solver,
            "h_tilde_min": res.h,
            "V_min": res.V,
            "rows_violated_by_nominal": int(np.sum(qp.L @ qp.u_nominal < qp.b)),
            "rows_active_at_answer": active_rows,
        }
    description = (
        "paper arm (gear 100, ctrlrange [-1, 1], g = 0, RK4 1 ms), q = (-π/2 - 0.16, -π/12) rad, "
        f"q̇ = {list(QD0)} rad/s, û = {list(U_NOMINAL)}, τ_d = {TAU_D} s, α(h̃) = {ALPHA}·h̃; "
        "P1: one sphere (0, -2) r 0.2 m, no ctrl bounds; P2: the same with the ctrl box; "
        "P8: eight spheres and the ctrl box"
        + f" ({answers['P8']['rows_active_at_answer']} rows active at the answer, "
        f"{answers['P8']['rows_violated_by_nominal']} violated by û)."
    )
    notes = [
        "Peers of P1/P2/P8 through qpsolvers and cvxpy are timed end to end: our build_qp (the "
        "MuJoCo rows) plus their solve, i.e. our filter with the solver swapped; cbfpy is timed "
        "as CBF.safety_filter(z, û), its own JAX dynamics included, plus np.asarray of the answer.",
        "cbfpy relaxes its QP (relax_qp=True, its default; ElastiQP has no hard form); its L1 "
        "penalties (1e3 rows, 1e5 bounds) are exact here, so the relaxed answer is the QP's.",
        "The sampled filter is timed at a fixed state: it keeps its previous answer and "
        "linearizes there, so each call is one linearization (nu + 1 one-period simulations) "
        "and a solve, without the re-linearization a moving state may add.",
    ]
    return {
        "schema": SCHEMA,
        "machine": machine.finish(machine_record),
        "settings": {
            "calls": settings.calls,
            "min_calls": settings.min_calls,
            "seconds_per_case": settings.seconds_per_case,
            "rounds": settings.rounds,
            "warmup": settings.warmup,
            "check_states": settings.check_states,
            "quick": settings.quick,
            "timer": "time.perf_counter_ns around each call",
            "gc_disabled_during_timing": True,
            "timer_overhead_median_us": overhead["median_us"],  # an empty call, not subtracted
            "wall_s": time.perf_counter() - t_start,
        },
        "problem": {
            "description": description,
            "q": list(Q0),
            "qd": list(QD0),
            "u_nominal": list(U_NOMINAL),
            "time_headway_s": TAU_D,
            "alpha_per_s": ALPHA,
            "problems": answers,
        },
        "cases": records,
        "ratios": compute_ratios(medians, cases),
        "targets": evaluate_targets(medians, skipped, settings.quick),
        "physics": envstep.physics_bounds(counts, {r["key"]: r for r in records}),
        "vector": vector,
        "agreement": agreement,
        "skipped": skipped,
        "notes": notes,
    }


def run(args: argparse.Namespace) -> int:
    """``mjcbf bench speed``: measure, print, write results.json, results.md and medians.png
    into ``--out`` (default: a fresh ``out/bench/speed-<time>``; checked before measuring)."""
    settings = settings_from(args)
    out = output_folder(args, "speed")
    quiet = bool(getattr(args, "quiet", False))
    results = run_benchmark(
        settings, peers=not getattr(args, "no_peers", False), progress=not quiet
    )
    out.mkdir(parents=True, exist_ok=True)
    results["settings"]["wall_s"] = round(results["settings"]["wall_s"], 1)
    written = files.write_results(out, results)
    written.append(out / "results.md")
    written[-1].write_text(render_markdown(results), encoding="utf-8")
    if not getattr(args, "no_plot", False):
        plot(results, out / "medians.png")
        written.append(out / "medians.png")
    if not quiet:
        print_summary(results)
        for path in written:
            print(f"  wrote {path}")
    return 0
