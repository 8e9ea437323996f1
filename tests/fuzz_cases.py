"""Property-based fuzzing of the public API with hostile values (issue 12).

Hypothesis draws examples of constructors (``CBFFilter``, ``Sphere``, ``HalfSpace``, ``Geom``,
``Subtree``, ``SafeActionWrapper``, ``VectorSafeActionWrapper``), ``filter`` calls at hostile
states, wrapper steps and ``mjcbf.cli.main`` argv: NaN, ±inf, 1e308, -0.0, tiny floats, bools,
complex, strings, None, wrong shapes, empty lists, NaN/huge qpos and qvel, obstacles centred on
the point or around it, unknown names.

Every example runs in a persistent worker subprocess (``tests/fuzz_worker.py``, one per test, fed
JSON lines on stdin) so that a segfault in MuJoCo or in a compiled kernel is caught: a worker that
dies or does not answer in time is a failure naming the example, and it is restarted. The worker's
checks are listed in its docstring: only ``MjcbfError`` is raised, u is finite of shape (nu,), a
sampled-data or shielded filter's ``feasible=True`` means V ≥ 0 after every physics step of the
coming period (recomputed by ``SafetyMonitor`` on a copy of the state stepped by MuJoCo), and a
state already inside is never feasible.

``tests/test_fuzz.py`` runs this file in a fresh interpreter (``python -m pytest
tests/fuzz_cases.py``): Hypothesis's draws turned out to depend on what ran before them in the
same process, and a fuzz run must be the same on every CI run.

Failures are collected over all examples (no shrinking, so the time stays bounded) and reported
together at the end of each test, one line per distinct kind with its smallest example. Set
``MJCBF_FUZZ_REPORT=path.json`` to also write every failure there.
"""

from __future__ import annotations

import json
import math
import os
import select
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from hypothesis import HealthCheck, example, given, seed, settings
from hypothesis import strategies as st

WORKER = Path(__file__).with_name("fuzz_worker.py")
START_TIMEOUT = 60.0  # [s] import of mjcbf, mujoco, numba's cached kernels
NQ = {"arm2": 2, "arm7": 7}
NAN, INF = math.nan, math.inf
PI = math.pi

S = st.SearchStrategy[Any]
SCALE = int(os.environ.get("MJCBF_FUZZ_SCALE", "1"))
SEED = int(os.environ["MJCBF_FUZZ_SEED"]) if os.environ.get("MJCBF_FUZZ_SEED") else None


# --- the worker -------------------------------------------------------------------------------
class Worker:
    """One ``fuzz_worker.py`` subprocess, restarted after it dies."""

    def __init__(self) -> None:
        self.proc: subprocess.Popen[bytes] | None = None
        self.log = tempfile.NamedTemporaryFile(prefix="mjcbf-fuzz-", suffix=".log", delete=False)
        self._buffer = b""

    def _start(self) -> None:
        self.log.seek(0)  # the log of this process only
        self.log.truncate()
        env = {**os.environ, "PYTHONFAULTHANDLER": "1"}
        self.proc = subprocess.Popen(
            [sys.executable, str(WORKER)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self.log,
            env=env,
        )
        self._buffer = b""
        ready = self._read_line(START_TIMEOUT)
        if ready is None:
            raise RuntimeError(f"the fuzz worker did not start: {self._log_tail()}")

    def _read_line(self, timeout: float) -> bytes | None:
        """One line from the worker, or None on EOF or timeout."""
        assert self.proc is not None and self.proc.stdout is not None
        fd = self.proc.stdout.fileno()
        deadline = time.monotonic() + timeout
        while b"\n" not in self._buffer:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            readable, _, _ = select.select([fd], [], [], left)
            if not readable:
                return None
            chunk = os.read(fd, 1 << 16)
            if not chunk:
                return None
            self._buffer += chunk
        line, _, self._buffer = self._buffer.partition(b"\n")
        return line

    def _log_tail(self, n: int = 1500) -> str:
        self.log.flush()
        text = Path(self.log.name).read_text(errors="replace")
        return text[-n:]

    def _stop(self) -> int | None:
        if self.proc is None:
            return None
        proc, self.proc = self.proc, None
        if proc.poll() is None:
            proc.kill()
        return proc.wait()

    def run(
        self, request: dict[str, Any], timeout: float
    ) -> tuple[list[dict[str, str]], dict[str, int]]:
        """The worker's failures and counts for one example; a dead or silent worker is a
        failure."""
        if self.proc is None or self.proc.poll() is not None:
            self._stop()
            self._start()
        assert self.proc is not None and self.proc.stdin is not None
        try:
            self.proc.stdin.write(json.dumps(request).encode() + b"\n")
            self.proc.stdin.flush()
        except BrokenPipeError:
            pass
        line = self._read_line(timeout)
        if line is None:
            alive = self.proc.poll() is None
            rc = self._stop()
            what = f"no answer within {timeout:.0f} s" if alive else f"worker died, rc={rc}"
            key = "worker timed out" if alive else f"worker died (rc={rc})"
            return [{"key": key, "detail": f"{what}; stderr tail: {self._log_tail()}"}], {}
        answer = json.loads(line)
        return answer["failures"], answer["stats"]

    def close(self) -> None:
        if self.proc is not None and self.proc.stdin is not None:
            self.proc.stdin.close()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                pass
        self._stop()
        self.log.close()
        Path(self.log.name).unlink(missing_ok=True)


def encode(value: Any) -> Any:
    """JSON-able form of a drawn value (complex and tuples tagged; NaN/inf as JSON's NaN)."""
    if isinstance(value, complex):
        return {"__complex__": [value.real, value.imag]}
    if isinstance(value, tuple):
        return {"__tuple__": [encode(v) for v in value]}
    if isinstance(value, list):
        return [encode(v) for v in value]
    if isinstance(value, dict):
        return {k: encode(v) for k, v in value.items()}
    return value


def fuzz(
    kind: str,
    examples: S,
    max_examples: int,
    timeout: float = 20.0,
    require: dict[str, int] | None = None,
    explicit: tuple[dict[str, Any], ...] = (),
) -> Callable[[], None]:
    """A test: every drawn example through one worker; all failures reported at the end.
    ``require``: the least count of each of the worker's ``stats`` over the run (so that the
    checks are not vacuous, e.g. some sampled-data answers were feasible and checked);
    ``explicit``: examples always run first (the failures found so far, kept as regressions).

    ``MJCBF_FUZZ_SCALE=k`` runs k times the examples and ``MJCBF_FUZZ_SEED=n`` draws other ones
    (for a deeper search by hand; the default run is deterministic)."""

    def test() -> None:
        worker = Worker()
        found: dict[str, tuple[str, str]] = {}  # key -> (smallest example, detail)
        counts: dict[str, int] = {}
        stats: dict[str, int] = {"examples": 0}

        @settings(
            max_examples=max_examples * SCALE,
            deadline=None,
            derandomize=SEED is None,
            database=None,
            suppress_health_check=list(HealthCheck),
        )
        @given(examples)
        def run(spec: dict[str, Any]) -> None:
            request = {"kind": kind, "spec": encode(spec)}
            text = json.dumps(request["spec"])
            failures, seen = worker.run(request, timeout)
            stats["examples"] += 1
            for what, n in seen.items():
                stats[what] = stats.get(what, 0) + n
            for failure in failures:
                key = failure["key"]
                counts[key] = counts.get(key, 0) + 1
                if key not in found or len(text) < len(found[key][0]):
                    found[key] = (text, failure["detail"])

        for spec in explicit:
            run = example(spec)(run)
        if SEED is not None:
            run = seed(SEED)(run)
        try:
            run()
        finally:
            worker.close()
        print(f"{test.__name__}: {json.dumps(stats, sort_keys=True)}")
        report = os.environ.get("MJCBF_FUZZ_REPORT")
        if report:
            path = Path(report)
            old = json.loads(path.read_text()) if path.exists() else {}
            old[test.__name__] = {
                "stats": stats,
                "failures": {
                    k: {"count": counts[k], "example": e, "detail": d}
                    for k, (e, d) in found.items()
                },
            }
            path.write_text(json.dumps(old, indent=1))
        assert not found, f"{len(found)} kind(s) of failure in {kind} examples:\n" + "\n".join(
            f"- {key} (x{counts[key]}): {detail}\n    example: {spec}"
            for key, (spec, detail) in sorted(found.items())
        )
        short = {k: (stats.get(k, 0), n) for k, n in (require or {}).items() if stats.get(k, 0) < n}
        assert not short, f"too few examples exercised (seen, required): {short}; stats {stats}"

    return test


# --- hostile values ---------------------------------------------------------------------------
HOSTILE_FLOATS = [NAN, INF, -INF, 1e308, -1e308, -0.0, 0.0, 5e-324, 2.2e-308, 1e-12, 1e12, -1.0]
hostile_float = st.sampled_from(HOSTILE_FLOATS)
hostile_scalar: S = st.one_of(
    hostile_float,
    st.booleans(),
    st.builds(complex, st.sampled_from([0.0, 1.0, NAN]), st.sampled_from([1.0, -1.0, INF])),
    st.sampled_from(["", "nan", "1.5", "auto", "end_effector", "sampled", "ü"]),
    st.none(),
    st.just([]),
    st.lists(hostile_float, min_size=1, max_size=3),
    st.sampled_from([0, -1, 3, 2**63, -(2**70)]),
    st.builds(
        lambda x, d: {"__array__": [x], "dtype": d},
        hostile_float,
        st.sampled_from(["float32", "complex128", "object"]),
    ),
)


def mix(valid: S, hostile: S = hostile_scalar, percent: int = 25) -> S:
    """``valid`` most of the time, ``hostile`` ``percent`` % of the time."""
    # sampled_from is close to uniform (integers() favours its bounds); index 0, the simplest
    # choice, is valid
    return st.sampled_from(range(100)).flatmap(lambda k: hostile if k >= 100 - percent else valid)


def number(lo: float, hi: float, percent: int = 15) -> S:
    return mix(st.floats(lo, hi), hostile_float, percent)


def vector(n: int, lo: float, hi: float, percent: int = 15) -> S:
    return st.lists(number(lo, hi, percent), min_size=n, max_size=n)


def obj(name: str, *args: Any, **kwargs: Any) -> dict[str, Any]:
    return {"__obj__": name, "args": list(args), "kwargs": kwargs}


# --- obstacles, robots, states ----------------------------------------------------------------
def sphere(dim: int, percent: int) -> S:
    centre = st.one_of(
        vector(dim, -2.5, 2.5, percent),
        st.just({"__tip__": dim}),  # centred on the point
        st.just([0.0, -2.0, 0.0][:dim]),  # the paper's obstacle
        st.just([2.0, 0.0, 0.0][:dim]),  # around the arm's tip at qpos0 (MuJoCo's auto-reset)
    )
    radius = mix(
        st.floats(0.01, 1.0), st.sampled_from([*HOSTILE_FLOATS, 1e6, "0.2", None]), percent
    )
    return st.builds(lambda c, r: obj("Sphere", c, r), mix(centre, percent=percent), radius)


def halfspace(percent: int) -> S:
    normal = st.sampled_from([[0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1e-13, 0.0]])
    return st.builds(
        lambda n, o: obj("HalfSpace", n, o), mix(normal, percent=percent), number(-3, 3, percent)
    )


GEOM_NAMES = {
    "arm2": ["obstacle_geom", "grid_floor", "base_geom", "link1_geom", "tip_marker"],
    "arm7": ["obstacle", "floor", "goal", "base_geom", "link7_geom"],
}
BAD_NAMES = ["nope", "", "ü", "OBSTACLE"]


def geom(model: str, percent: int) -> S:
    good = st.sampled_from(GEOM_NAMES[model])
    name = mix(good, st.sampled_from(BAD_NAMES) | hostile_scalar, percent)
    return st.builds(lambda n: obj("Geom", n), name)


def obstacles(model: str, robot: bool, percent: int) -> S:
    if robot:
        one = st.one_of(sphere(3, percent), geom(model, percent))
    else:
        one = st.one_of(sphere(2, percent), sphere(3, percent), halfspace(percent))
        one = one | geom(model, percent)
    hostile = st.sampled_from([[], None, "Sphere", 3.0, [None], [[0.0, -2.0], 0.2]])
    return mix(st.one_of(st.lists(one, min_size=1, max_size=3), one), hostile, percent)


def robot(model: str, percent: int) -> S:
    bodies = ["link1", "link3", "link7"]
    names = ["link1_geom", "link2_geom", "link7_geom", "tool_marker"]
    hostile = st.one_of(
        st.builds(lambda b: obj("Subtree", b), st.sampled_from(["world", "nope", "", 3, None])),
        st.sampled_from([[], "link1_geom", ["nope"], [3], ["floor", "link1_geom"]]),
        hostile_scalar,
    )
    valid = st.one_of(
        st.just(obj("Subtree", "link1")),
        st.builds(lambda b: obj("Subtree", b), st.sampled_from(bodies)),
        st.lists(st.sampled_from(names), min_size=2, max_size=3, unique=True),
    )
    if model == "arm2":  # the arm's links collide with nothing: no robot geoms to guard
        valid = st.builds(lambda b: obj("Subtree", b), st.sampled_from(["link1", "link2"]))
    return mix(valid, hostile, percent)


def state(model: str, percent: int) -> S:
    nq = NQ[model]
    special = (
        st.sampled_from([[-PI / 2, 0.0], [-PI / 2 - 0.25, -PI / 8], [-PI / 2 + 0.05, 0.05]])
        if model == "arm2"
        else vector(nq, -1.0, 1.0, 0)
    )
    qpos = mix(st.one_of(vector(nq, -PI, PI, percent), special), st.none(), 30)
    qvel = mix(vector(nq, -5.0, 5.0, percent), st.one_of(st.none(), vector(nq, -1e6, 1e6, 50)))
    # the obstacle's mocap body (both models): moved anywhere, onto the robot, or to NaN
    mocap = mix(
        st.one_of(st.none(), st.none(), vector(3, -1.0, 1.0, 0)),
        st.lists(hostile_float, min_size=3, max_size=3),
        percent,
    )
    quat = mix(
        st.one_of(st.none(), st.none(), vector(4, -1.0, 1.0, 0)),
        st.sampled_from([[0.0, 0.0, 0.0, 0.0], [NAN, 0.0, 0.0, 1.0], [1e308, 0.0, 0.0, 1e308]]),
        percent,
    )
    return st.fixed_dictionaries(
        {"qpos": qpos, "qvel": qvel, "mocap_pos": mocap, "mocap_quat": quat}
    )


def action(nu: int, lo: float, hi: float, percent: int = 20) -> S:
    return mix(
        vector(nu, lo, hi, 10),
        st.one_of(
            hostile_scalar,
            st.lists(hostile_scalar, min_size=nu, max_size=nu),
            st.lists(st.floats(lo, hi), min_size=nu + 1, max_size=nu + 1),
            st.just([[0.0] * nu]),
            st.builds(
                lambda x, d: {"__array__": x, "dtype": d},
                vector(nu, lo, hi, 30),
                st.sampled_from(["float32", "int64", "bool", "complex128"]),
            ),
        ),
        percent,
    )


# --- constructor arguments --------------------------------------------------------------------
ALPHA_TAGS = ["nan", "str", "none", "complex", "huge", "array"]
BOUNDS_VALID = ["auto", ((-1.0, -1.0), (1.0, 1.0)), ((-0.5, -0.5), (0.5, 0.5))]
BOUNDS_HOSTILE = [
    None,  # unbounded on a ctrl-limited model
    ((-2.0, -2.0), (2.0, 2.0)),  # wider than the ctrlrange
    ((-INF, -INF), (INF, INF)),
    ((1.0, 1.0), (-1.0, -1.0)),
    ((NAN, -1.0), (1.0, 1.0)),
    ((-1.0,), (1.0,)),
    [1.0],
    [],
    5.0,
    "nope",
    ((0.0, 0.0), (0.0, 0.0)),
    ((-1e308, -1e308), (1e308, 1e308)),
]


def filter_kwargs(model: str, percent: int, robot_mode: bool) -> S:
    """Keyword arguments of ``CBFFilter`` (``percent``: how often each is hostile)."""
    bounds_valid = BOUNDS_VALID if model == "arm2" else ["auto"]
    arm2 = model == "arm2"
    kw: dict[str, S] = {
        "obstacles": obstacles(model, robot_mode, percent),
        "time_headway": mix(st.sampled_from([0.2, 1.8]) | st.floats(0.01, 3.0), percent=percent),
        "alpha": mix(
            st.sampled_from([1.0, 10.0]) | st.floats(0.1, 30.0) | st.just({"__alpha__": "cubic"}),
            hostile_scalar | st.sampled_from([{"__alpha__": t} for t in ALPHA_TAGS]),
            percent,
        ),
        "ctrl_bounds": mix(
            st.sampled_from(bounds_valid),
            st.sampled_from(BOUNDS_HOSTILE) | hostile_scalar,
            percent,
        ),
        "solver": mix(
            st.sampled_from(["auto", "auto", "osqp", "daqp", "quadprog"]),
            st.sampled_from(["nope", "", None, 3, "AUTO"]),
            percent,
        ),
        "discretization": mix(
            st.sampled_from(["continuous", "sampled", "sampled"] if arm2 else ["sampled"]),
            percent=percent,
        ),
        "period_steps": mix(
            st.sampled_from([1, 2, 5, 10] if arm2 else [10]),
            st.sampled_from([0, -1, 1.5, 2.0, NAN, INF, True, "3", 1e308, None, 2**63]),
            percent,
        ),
        "shield": mix(st.sampled_from(["auto", "on", "off"]), percent=percent),
        # the arm has no limited joint and no collision geom of its own
        "self_collision": mix(st.just(False) if arm2 else st.booleans(), percent=percent),
        "joint_limits": mix(st.just(False) if arm2 else st.booleans(), percent=percent),
    }
    if robot_mode:
        kw["robot"] = robot(model, percent)
    else:
        kw["point"] = mix(
            st.sampled_from([None, "end_effector", "link2", "link1"]),
            st.sampled_from(["nope", "", "obstacle", "world", 5, None]) | hostile_scalar,
            percent,
        )
    return st.fixed_dictionaries(kw)


def filter_examples(model: str, percent: int, calls: int, robot_mode: bool | None = None) -> S:
    nu = NQ[model]
    lo, hi = (-2.0, 2.0) if model == "arm2" else (-3.0, 3.0)
    data = mix(  # the data argument of filter(): the filter's own, or a stand-in
        st.none(), st.sampled_from(["other_model", "arm7", "none", "str", "model", "list"]), 5
    )
    one_call = st.fixed_dictionaries(
        {
            "state": mix(st.none(), state(model, 20), 60),
            "u": action(nu, lo, hi, percent),
            "data": data,
        }
    )
    modes = st.just(robot_mode) if robot_mode is not None else st.sampled_from([False, True])
    return st.fixed_dictionaries(
        {
            "model": st.just(model),
            "seed": st.integers(0, 1000),
            "ctor": modes.flatmap(lambda r: filter_kwargs(model, percent, r)),
            "model_arg": mix(  # the model argument: the model, or a stand-in
                st.none(), st.sampled_from(["arm7", "none", "str", "list"]), percent // 4
            ),
            "calls": st.lists(one_call, min_size=1, max_size=calls),
        }
    ).map(_first_state)


def _first_state(spec: dict[str, Any]) -> dict[str, Any]:
    """The first call always sets a state (the point of ``__tip__``)."""
    if spec["calls"][0]["state"] is None and spec["model"] == "arm2":
        spec["calls"][0]["state"] = {"qpos": [-PI / 2 - 0.25, -PI / 8], "qvel": [0.0, 0.0]}
    return spec


# --- wrappers ---------------------------------------------------------------------------------
def wrapper_kwargs(env: str, percent: int) -> S:
    model = "arm7" if env == "Arm7" else "arm2"
    use_robot = env == "Arm7"
    own = {
        "Reach": obj("Sphere", (1.3, 0.0), 0.2),
        "TwoLinkArm": obj("Sphere", (0.0, -2.0), 0.2),
        "Arm7": obj("Geom", "obstacle"),
    }[env]
    kw: dict[str, S] = {
        "obstacles": st.one_of(st.just([own]), st.just(own), obstacles(model, use_robot, percent)),
        "time_headway": mix(st.sampled_from([0.2, 1.8]), percent=percent),
        "alpha": mix(st.sampled_from([1.0, 10.0]), percent=percent),
        "discretization": mix(
            st.sampled_from(["sampled", "sampled", "continuous"]), percent=percent
        ),
        "shield": mix(st.sampled_from(["auto", "on", "off"]), percent=percent),
        "ctrl_bounds": mix(st.just("auto"), percent=percent),
        "solver": mix(st.sampled_from(["auto", "osqp"]), percent=percent),
    }
    if use_robot:
        kw["robot"] = mix(st.just(obj("Subtree", "link1")), percent=percent)
        kw["self_collision"] = mix(st.booleans(), percent=percent)
        kw["joint_limits"] = mix(st.booleans(), percent=percent)
    else:
        kw["point"] = mix(st.sampled_from(["end_effector", None]), percent=percent)
    return st.fixed_dictionaries(kw)


def reset_kwargs(env: str) -> S:
    seed = st.integers(0, 2**31 - 1)
    if env == "TwoLinkArm":
        options = mix(
            st.sampled_from([None, {"scenario": "paper"}, {"scenario": "paper-vertical"}]),
            st.sampled_from([{"scenario": "nope"}, {"scenario": 3}, {"scenario": ""}]),
            20,
        )
    elif env == "Arm7":
        options = mix(
            st.none(),
            st.one_of(
                st.fixed_dictionaries({"qpos": mix(vector(7, -1.0, 1.0, 30), hostile_scalar, 30)}),
                st.fixed_dictionaries({"qvel": vector(7, -1.0, 1.0, 40)}),
                st.fixed_dictionaries({"obstacle_pos": vector(3, -1.0, 1.0, 40)}),
                st.fixed_dictionaries({"obstacle_yaw": hostile_scalar}),
                st.fixed_dictionaries({"goal": hostile_scalar}),
                st.just({"nope": 1}),
            ),
            40,
        )
    else:
        options = st.none()
    return st.fixed_dictionaries({"seed": seed, "options": options})


def wrapper_examples(env: str, steps: int) -> S:
    model = "arm7" if env == "Arm7" else "arm2"
    nu = NQ[model]
    lo, hi = (-1.5, 1.5) if model == "arm2" else (-3.0, 3.0)
    one = st.fixed_dictionaries(
        {"state": mix(st.none(), state(model, 20), 25), "action": action(nu, lo, hi)}
    )
    return st.fixed_dictionaries(
        {
            "env": mix(st.just(env), st.sampled_from(["CartPole", "Pendulum"]), 6),
            "kwargs": wrapper_kwargs(env, 6),
            "reset": reset_kwargs(env),
            "steps": st.lists(one, min_size=1, max_size=steps),
        }
    )


def vector_examples(steps: int) -> S:
    def build(n: int) -> S:
        one = st.fixed_dictionaries(
            {
                "states": mix(st.none(), st.lists(state("arm2", 20), min_size=n, max_size=n), 25),
                "actions": mix(
                    st.lists(vector(2, -1.5, 1.5, 10), min_size=n, max_size=n),
                    st.one_of(
                        hostile_scalar,
                        st.lists(vector(2, -1.5, 1.5, 10), min_size=n + 1, max_size=n + 1),
                        vector(2, -1.0, 1.0, 0),
                        st.lists(hostile_scalar, min_size=n, max_size=n),
                    ),
                    20,
                ),
            }
        )
        return st.fixed_dictionaries(
            {
                "env": mix(st.sampled_from(["Reach", "TwoLinkArm"]), st.just("CartPole"), 8),
                "num_envs": st.just(n),
                "seed": st.integers(0, 1000),
                "obstacles": mix(
                    st.just([obj("Sphere", (1.3, 0.0), 0.2)]),
                    st.one_of(obstacles("arm2", False, 30), hostile_scalar),
                    12,
                ),
                "kwargs": wrapper_kwargs("Reach", 5).map(
                    lambda kw: {k: v for k, v in kw.items() if k != "obstacles"}
                ),
                "steps": st.lists(one, min_size=1, max_size=steps),
            }
        )

    return st.integers(1, 3).flatmap(build)


# --- the command line -------------------------------------------------------------------------
DURATIONS = [
    "nan",
    "inf",
    "-inf",
    "-1",
    "0",
    "-0.0",
    "1e-308",
    "5e-324",
    "1e-9",
    "0.0004",
    "0.0006",
    "0.003",
    "1e15",
    "1e20",
    "1e300",
    "1e308",
    "1e309",
    "abc",
    "",
    "0x10",
]
GAINS = ["nan", "inf", "-1", "0", "1e-300", "5e-324", "1e308", "abc", "1e-9", "1e9"]
ENV_RUNS = [
    ["--env", "mjcbf/Arm7-v0", "--robot", "link1", "--obstacle", "obstacle"],
    ["--env", "mjcbf/Arm7-v0", "--point", "end_effector", "--obstacle", "obstacle"],
    ["--env", "mjcbf/TwoLinkArm-v0", "--point", "end_effector", "--obstacle", "obstacle_geom"],
    ["--env", "mjcbf/TwoLinkArmReach-v0", "--point", "end_effector", "--obstacle", "obstacle_geom"],
]
ENV_RUNS_HOSTILE = [
    ["--env", "mjcbf/Arm7-v0", "--robot", "nope", "--obstacle", "obstacle"],
    ["--env", "mjcbf/Arm7-v0", "--robot", "world", "--obstacle", "obstacle"],
    ["--env", "mjcbf/Arm7-v0", "--robot", "link1", "--obstacle", "nope"],
    ["--env", "mjcbf/Arm7-v0", "--robot", "link1", "--obstacle", "link2_geom"],
    [
        "--env",
        "mjcbf/Arm7-v0",
        "--robot",
        "link1",
        "--obstacle",
        "obstacle",
        "--obstacle",
        "obstacle",
    ],
    ["--env", "mjcbf/Arm7-v0", "--robot", "link1", "--obstacle", "floor"],
    ["--env", "mjcbf/Arm7-v0", "--point", "nope", "--obstacle", "obstacle"],
    [
        "--env",
        "mjcbf/Arm7-v0",
        "--point",
        "end_effector",
        "--robot",
        "link1",
        "--obstacle",
        "obstacle",
    ],
    ["--env", "mjcbf/Arm7-v0", "--robot", "link1"],
    ["--env", "mjcbf/Arm7-v0", "--obstacle", "obstacle"],
    ["--env", "mjcbf/Nope-v0", "--robot", "link1", "--obstacle", "obstacle"],
    ["--env", "nope", "--point", "tip", "--obstacle", "x"],
    ["--env", "", "--point", "tip", "--obstacle", "x"],
    ["--env", "CartPole-v1", "--point", "tip", "--obstacle", "x"],
    ["--env", "Pendulum-v1", "--point", "tip", "--obstacle", "x"],
    ["--env", "mjcbf/TwoLinkArm-v0", "--point", "end_effector", "--obstacle", "grid_floor"],
    ["--scenario", "paper", "--env", "mjcbf/Arm7-v0"],
]
SCENARIOS = [["--scenario", "paper"], ["--scenario", "paper-vertical"], []]
SCENARIOS_HOSTILE = [
    ["--scenario", "nope"],
    ["--scenario", ""],
    ["--robot", "link1"],
    ["--seed", "3"],
]


def _slots(mode: str) -> dict[str, tuple[list[list[str]], list[list[str]]]]:
    """Each option of a run: (valid choices, hostile choices)."""
    gain = [[g] for g in GAINS]
    slots = {
        "what": (SCENARIOS, SCENARIOS_HOSTILE)
        if mode == "scenario"
        else (ENV_RUNS, ENV_RUNS_HOSTILE),
        "duration": (
            [["--duration", "0.02"], ["--duration", "0.04"]],
            [["--duration", d] for d in DURATIONS],
        ),
        "alpha": ([[], ["--alpha", "10"]], [["--alpha", *g] for g in gain]),
        "time_headway": (
            [[], ["--time-headway", "0.2"]],
            [["--time-headway", *g] for g in gain],
        ),
        "shield": ([[], ["--shield", "on"], ["--shield", "off"]], [["--shield", "nope"]]),
        "discretization": (
            [[], ["--discretization", "continuous"]],
            [["--discretization", "x"]],
        ),
        "out": (
            [["--out", "{OUT}"], ["--out", "{FULL}", "--force"]],
            [["--out", "{FILE}"], ["--out", "{FULL}"], ["--out", ""], ["--out", "a_file/x"]],
        ),
    }
    if mode == "env":
        slots["seed"] = (
            [[], ["--seed", "7"]],
            [["--seed", "-1"], ["--seed", str(2**70)], ["--seed", "x"], ["--seed", "2**32"]],
        )
        slots["policy"] = ([[], ["--policy", "random"]], [["--policy", "nope"]])
    return slots


def cli_examples() -> S:
    """simulate/compare argv, valid but for 0-2 hostile options (each alone is judged)."""

    def build(mode: str) -> S:
        slots = _slots(mode)
        names = sorted(slots)
        hostile = st.sampled_from([1, 1, 1, 2, 0]).flatmap(
            lambda k: st.lists(st.sampled_from(names), min_size=k, max_size=k, unique=True)
        )

        def argv(bad: list[str]) -> S:
            parts = [st.sampled_from(slots[n][1] if n in bad else slots[n][0]) for n in names]
            return st.tuples(
                st.sampled_from(["simulate", "simulate", "compare"]), st.booleans(), *parts
            )

        return hostile.flatmap(argv).map(
            lambda t: {
                "argv": [
                    t[0],
                    *(["--no-filter"] if t[1] and t[0] == "simulate" else []),
                    *[a for part in t[2:] for a in part],
                    "--no-video",
                    "--no-plots",
                    "--quiet",
                ]
            }
        )

    demo = st.builds(
        lambda d, out: {"argv": ["demo", "--quiet", "--duration", d, "--out", out]},
        st.sampled_from(["nan", "-1", "0", "inf", "abc", "1e-9"]),
        st.sampled_from(["{OUT}", "{FILE}"]),
    )
    return mix(st.sampled_from(["scenario", "env"]).flatmap(build), demo, 5)


# --- the failures found so far, always run first ----------------------------------------------
ARM7_U = [0.0, 0.3, 0.0, -1.5, 0.0, 1.2, 0.0]


def _arm2_call(ctor: dict[str, Any], qpos: list[float], qvel: list[float]) -> dict[str, Any]:
    state = {"qpos": qpos, "qvel": qvel, "mocap_pos": None, "mocap_quat": None}
    return {
        "model": "arm2",
        "seed": 0,
        "model_arg": None,
        "ctor": ctor,
        "calls": [{"state": state, "u": [0.0, 0.0], "data": None}],
    }


def _arm7_call(qpos: list[float] | None, qvel: list[float] | None, **ctor: Any) -> dict[str, Any]:
    state = {"qpos": qpos, "qvel": qvel, "mocap_pos": None, "mocap_quat": None}
    kwargs = {
        "obstacles": [obj("Geom", "obstacle")],
        "robot": obj("Subtree", "link1"),
        "time_headway": 0.2,
        "alpha": 10.0,
        "discretization": "sampled",
        "period_steps": 10,
        **ctor,
    }
    return {
        "model": "arm7",
        "seed": 3,
        "model_arg": None,
        "ctor": kwargs,
        "calls": [{"state": state, "u": ARM7_U, "data": None}],
    }


AROUND_QPOS0 = [obj("Sphere", (2.0, 0.0), 0.3)]  # the tip's position at qpos = 0
PAPER_ARM_FOUND: tuple[dict[str, Any], ...] = (
    # a named QP solver, qpos beyond MuJoCo's 1e10: feasible, though mj_step resets the arm
    # to qpos0, inside the sphere
    _arm2_call(
        {
            "obstacles": AROUND_QPOS0,
            "discretization": "sampled",
            "period_steps": 5,
            "shield": "off",
            "solver": "daqp",
        },
        [1e308, 0.0],
        [0.0, 0.0],
    ),
    _arm2_call(
        {
            "obstacles": AROUND_QPOS0,
            "discretization": "sampled",
            "period_steps": 5,
            "shield": "on",
            "solver": "quadprog",
        },
        [1e11, 0.0],
        [0.0, 0.0],
    ),
    # the shield certifies a state where mj_step finds a huge qacc (and resets the data)
    _arm2_call(
        {
            "obstacles": [obj("Sphere", (0.0, -2.2, -0.8), 0.3)],
            "point": "link1",
            "discretization": "sampled",
            "period_steps": 5,
            "shield": "on",
            "solver": "osqp",
        },
        [-2.88, 1.0],
        [0.0, 3.3e5],
    ),
)
PAPER_ARM_FOUND += (
    # the shield's braking plan is NaN at a finite but huge qvel (named solvers)
    _arm2_call(
        {
            "obstacles": [obj("Sphere", (0.0, -2.0), 0.2)],
            "discretization": "sampled",
            "period_steps": 1,
            "shield": "on",
            "solver": "daqp",
        },
        [-1.57, 0.0],
        [0.0, 1e200],
    ),
)
PAPER_ARM_FOUND += (
    # a class-K α (10 h̃³) overflows at h̃ = -1e200: OverflowError escapes CheckedAlpha
    _arm2_call(
        {"obstacles": [obj("HalfSpace", (1.0, 0.0), 1e200)], "alpha": {"__alpha__": "cubic"}},
        [-1.57, 0.0],
        [0.0, 0.0],
    ),
)
CONSTRUCTORS_FOUND = (
    # a model that is not a mujoco.MjModel: a TypeError from mj_name2id
    {
        **_arm2_call({"obstacles": [obj("Sphere", (0.0, -2.0), 0.2)]}, [0.0, 0.0], [0.0, 0.0]),
        "model_arg": "str",
    },
)
ARM7_FOUND = (
    # the shield's answer is NaN at finite but huge qvel or qpos
    _arm7_call(None, [0.0, 0.0, 0.0, 0.0, 1e155, 0.0, 0.0]),
    _arm7_call([0.0, 0.3, 0.0, -1.5, 1e308, 1.2, 0.0], None),
    # without the shield (DAQP, many rows): feasible at a qpos MuJoCo's step resets
    _arm7_call([0.0, 0.3, 0.0, -1.5, 0.0, 1.2, -1e308], None, shield="off"),
)
ARM7_WRAPPER_FOUND = (
    {
        "env": "Arm7",
        "kwargs": {
            "obstacles": [obj("Geom", "obstacle")],
            "robot": obj("Subtree", "link1"),
            "time_headway": 0.2,
            "alpha": 10.0,
        },
        "reset": {"seed": 3, "options": None},
        "steps": [
            {
                "state": {
                    "qpos": None,
                    "qvel": [0.0, 0.0, 0.0, 0.0, 1e308, 0.0, 0.0],
                    "mocap_pos": None,
                    "mocap_quat": None,
                },
                "action": ARM7_U,
            }
        ],
    },
)
TWO_LINK_WRAPPER_FOUND = (
    {
        "env": "TwoLinkArm",
        "kwargs": {"obstacles": [obj("Sphere", (0.0, -2.0), 0.2)], "solver": "osqp"},
        "reset": {"seed": 1, "options": {"scenario": "paper-vertical"}},
        "steps": [
            {
                "state": {
                    "qpos": [-1.57, 0.0],
                    "qvel": [0.0, 1e200],
                    "mocap_pos": None,
                    "mocap_quat": None,
                },
                "action": [0.2, 0.2],
            }
        ],
    },
)


# --- the tests --------------------------------------------------------------------------------
test_fuzz_constructors = fuzz(
    "filter", filter_examples("arm2", 40, 1), max_examples=120, explicit=CONSTRUCTORS_FOUND
)
test_fuzz_filter_paper_arm = fuzz(
    "filter",
    filter_examples("arm2", 2, 3, robot_mode=False),
    max_examples=110,
    require={"sampled feasible, checked over the period": 10, "inside at the call": 3},
    explicit=PAPER_ARM_FOUND,
)
test_fuzz_filter_arm7 = fuzz(
    "filter",
    filter_examples("arm7", 3, 2, robot_mode=True),
    max_examples=24,
    timeout=60.0,
    require={"sampled feasible, checked over the period": 2},
    explicit=ARM7_FOUND,
)
test_fuzz_wrapper_two_link = fuzz(
    "wrapper",
    st.sampled_from(["TwoLinkArm", "Reach"]).flatmap(lambda e: wrapper_examples(e, 3)),
    max_examples=50,
    require={"sampled feasible, checked over the period": 5},
    explicit=TWO_LINK_WRAPPER_FOUND,
)
test_fuzz_wrapper_arm7 = fuzz(
    "wrapper",
    wrapper_examples("Arm7", 2),
    max_examples=14,
    timeout=60.0,
    require={"sampled feasible, checked over the period": 1},
    explicit=ARM7_WRAPPER_FOUND,
)
test_fuzz_vector = fuzz(
    "vector",
    vector_examples(3),
    max_examples=30,
    require={"sampled feasible, checked over the period": 3},
)
test_fuzz_cli = fuzz(
    "cli", cli_examples(), max_examples=70, timeout=60.0, require={"main returned 0": 5}
)
for _name, _test in list(globals().items()):
    if _name.startswith("test_fuzz_"):
        _test.__name__ = _test.__qualname__ = _name
