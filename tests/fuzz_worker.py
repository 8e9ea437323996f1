"""The subprocess of tests/test_fuzz.py: runs one fuzz example per JSON line of stdin.

Each request is ``{"kind": ..., "spec": {...}}``; the answer is one JSON line ``{"failures":
[{"key": ..., "detail": ...}, ...]}`` (empty: the example passed). A crash of MuJoCo or of a
compiled kernel kills this process; the test sees the missing answer and restarts it.

Values that JSON cannot carry are tagged: ``{"__complex__": [re, im]}``, ``{"__array__": [...],
"dtype": "float32"}``, ``{"__obj__": "Sphere", "args": [...], "kwargs": {...}}`` (built inside the
checked call, so that a constructor's error is judged like any other),
``{"__alpha__": "nan"}`` (a callable α) and ``{"__tip__": k}`` (the k first coordinates of the end
effector at the example's first state: an obstacle centred on the point).

The checks, per example:

- every exception mjcbf raises is an ``MjcbfError`` (the CLI may also exit through argparse with
  status 0 or 2);
- every ``u`` is finite, of shape (nu,);
- ``feasible=True`` of a sampled-data filter (shielded or not): V ≥ 0 after every physics step of
  the coming control period, recomputed by ``SafetyMonitor`` on a copy of the state stepped with
  ctrl = u (MuJoCo's own physics, not the filter's prediction), with no MuJoCo instability warning;
- any filter: a state with V < 0 (or unmeasurable) at the call gives ``feasible=False``;
- the wrappers: ``info["cost"]`` is 1.0 when the recomputed V < 0 after a physics step;
- ``filter`` leaves qpos, qvel, mocap poses and time of ``data`` as they were.
"""

# ruff: noqa: I001  (mjcbf first: it registers the env ids)
from __future__ import annotations

import contextlib
import faulthandler
import json
import math
import os
import sys
import tempfile
import traceback
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

PROTOCOL = os.fdopen(os.dup(1), "w", encoding="utf-8")  # answers only; stray prints go to stderr
os.dup2(2, 1)
sys.stdout = sys.stderr
faulthandler.enable()
warnings.simplefilter("ignore")

import mjcbf  # noqa: E402
import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from mjcbf.envs.model import ArmParameters, build_model  # noqa: E402
from mjcbf.errors import MjcbfError  # noqa: E402
from mjcbf.safety.monitor import SafetyMonitor  # noqa: E402

MODEL = build_model(ArmParameters(gravity=9.81))
OBJECTS: dict[str, Callable[..., Any]] = {
    "Sphere": mjcbf.Sphere,
    "HalfSpace": mjcbf.HalfSpace,
    "Geom": mjcbf.Geom,
    "Subtree": mjcbf.Subtree,
}
ENVS = {
    "TwoLinkArm": mjcbf.ENV_ID,
    "Reach": mjcbf.REACH_ENV_ID,
    "Arm7": mjcbf.ARM7_ENV_ID,
    "CartPole": "CartPole-v1",  # not MuJoCo, Discrete actions
    "Pendulum": "Pendulum-v1",  # not MuJoCo, Box actions
}
UNSTABLE = (
    int(mujoco.mjtWarning.mjWARN_BADQPOS),
    int(mujoco.mjtWarning.mjWARN_BADQVEL),
    int(mujoco.mjtWarning.mjWARN_BADQACC),
)
_NO_RESULT = object()
OTHER_MODEL = build_model(ArmParameters(gravity=0.0, l2=0.8))  # same sizes, other parameters


def other_data(model: mujoco.MjModel, which: str | None, data: mujoco.MjData) -> Any:
    """The ``data`` argument of a call: the filter's own, or a hostile stand-in."""
    if which is None:
        return data
    if which == "other_model":  # the same sizes, another model
        other = mujoco.MjData(OTHER_MODEL)
        other.qpos[: min(2, model.nq)] = data.qpos[: min(2, model.nq)]
        mujoco.mj_forward(OTHER_MODEL, other)
        return other
    if which == "arm7":
        return ARM7_DATA
    return {"none": None, "str": "data", "model": model, "list": [0.0] * model.nq}[which]


def _arm7_data() -> mujoco.MjData:
    env = gym.make(mjcbf.ARM7_ENV_ID)
    env.reset(seed=0)
    data: mujoco.MjData = env.unwrapped.data  # type: ignore[attr-defined]
    return data


ARM7_DATA = _arm7_data()

MAX_HARNESS_STEPS = 2000


class Failures(list[dict[str, str]]):
    """The failures of one example, and counts of what it exercised (``stats``)."""

    def __init__(self) -> None:
        super().__init__()
        self.stats: dict[str, int] = {}

    def add(self, key: str, detail: str) -> None:
        self.append({"key": key, "detail": detail})

    def tally(self, what: str) -> None:
        self.stats[what] = self.stats.get(what, 0) + 1


class Refused(Exception):
    """An MjcbfError (allowed): the example goes no further along this path."""


def _where(err: BaseException) -> str:
    """The innermost frame of the traceback inside mjcbf (else the innermost frame)."""
    frames = traceback.extract_tb(err.__traceback__)
    inside = [f for f in frames if "/mjcbf/" in f.filename.replace(os.sep, "/")]
    if not frames:
        return "?"
    frame = (inside or frames)[-1]
    path = frame.filename.replace(os.sep, "/")
    path = path[path.rfind("/mjcbf/") + 1 :] if "/mjcbf/" in path else Path(path).name
    return f"{path}:{frame.lineno}"


def call(failures: Failures, what: str, fn: Callable[..., Any], *args: Any) -> Any:
    """``fn(*args)``; an MjcbfError raises ``Refused`` (allowed), anything else is a failure (then
    ``Refused`` too, so that the example stops there)."""
    try:
        return fn(*args)
    except MjcbfError as err:
        failures.tally(f"refused: {what}")
        raise Refused(f"{type(err).__name__}: {err}") from err
    except Exception as err:
        message = str(err).splitlines()[0][:300] if str(err) else ""
        failures.add(
            f"{what}: {type(err).__name__} at {_where(err)}",
            f"{what} raised {type(err).__name__} (not an MjcbfError): {message}",
        )
        raise Refused(type(err).__name__) from err


# --- decoding ---------------------------------------------------------------------------------
def decode(value: Any, tip: Any = None) -> Any:
    """The JSON value as Python objects; builds tagged mjcbf objects (may raise)."""
    if isinstance(value, list):
        return [decode(v, tip) for v in value]
    if not isinstance(value, dict):
        return value
    if "__complex__" in value:
        re, im = value["__complex__"]
        return complex(re, im)
    if "__array__" in value:
        items = decode(value["__array__"], tip)
        if np.dtype(value["dtype"]).kind in "biu":  # what such an array can hold
            items = np.clip(np.nan_to_num(np.asarray(items, dtype=float)), -1e18, 1e18)
        return np.array(items, dtype=value["dtype"])
    if "__tuple__" in value:
        return tuple(decode(value["__tuple__"], tip))
    if "__alpha__" in value:
        return ALPHAS[value["__alpha__"]]
    if "__tip__" in value:
        return [float(x) for x in tip[: int(value["__tip__"])]]
    if "__obj__" in value:
        args = decode(value.get("args", []), tip)
        kwargs = decode(value.get("kwargs", {}), tip)
        return OBJECTS[value["__obj__"]](*args, **kwargs)
    return {k: decode(v, tip) for k, v in value.items()}


def _alpha_nan(h: float) -> float:
    return math.nan


def _alpha_str(h: float) -> Any:
    return "fast"


def _alpha_none(h: float) -> Any:
    return None


def _alpha_complex(h: float) -> Any:
    return complex(h, 1.0)


def _alpha_huge(h: float) -> float:
    return 1e308 * h


def _alpha_cubic(h: float) -> float:
    return 10.0 * h**3


def _alpha_array(h: float) -> Any:
    return np.array([h, h])


ALPHAS: dict[str, Callable[[float], Any]] = {
    "nan": _alpha_nan,
    "str": _alpha_str,
    "none": _alpha_none,
    "complex": _alpha_complex,
    "huge": _alpha_huge,
    "cubic": _alpha_cubic,
    "array": _alpha_array,
}


# --- states and ground truth ------------------------------------------------------------------
def set_state(model: mujoco.MjModel, data: mujoco.MjData, state: dict[str, Any] | None) -> None:
    """Overwrite qpos/qvel and the first mocap body's pose (the obstacle's, in both models)
    (harness code: the spec gives the right sizes)."""
    if not state:
        return
    for key in ("qpos", "qvel"):
        if state.get(key) is not None:
            getattr(data, key)[:] = np.asarray(state[key], dtype=np.float64)
    if state.get("mocap_pos") is not None and model.nmocap:
        data.mocap_pos[0, : len(state["mocap_pos"])] = np.asarray(
            state["mocap_pos"], dtype=np.float64
        )
    if state.get("mocap_quat") is not None and model.nmocap:
        data.mocap_quat[0] = np.asarray(state["mocap_quat"], dtype=np.float64)


def copy_data(model: mujoco.MjModel, data: mujoco.MjData) -> mujoco.MjData:
    out = mujoco.MjData(model)
    mujoco.mj_copyData(out, model, data)
    return out


def state_tuple(data: mujoco.MjData) -> list[Any]:
    return [data.qpos.copy(), data.qvel.copy(), data.mocap_pos.copy(), data.mocap_quat.copy()]


def same_state(a: list[Any], b: list[Any]) -> bool:
    return all(np.array_equal(x, y, equal_nan=True) for x, y in zip(a, b, strict=True))


def ground_truth(
    model: mujoco.MjModel, monitor: SafetyMonitor, start: mujoco.MjData, u: Any, steps: int
) -> tuple[float, list[float], bool]:
    """(V at the state, V after each of ``steps`` physics steps with ctrl = u, whether MuJoCo
    warned of an instability), on copies of ``start``."""
    at = copy_data(model, start)
    V0 = float(monitor.distance(at))
    sim = copy_data(model, start)
    before = [int(sim.warning[w].number) for w in UNSTABLE]
    sim.ctrl[:] = u
    Vs = []
    for _ in range(steps):
        mujoco.mj_step(model, sim)
        Vs.append(float(monitor.distance(sim)))
    unstable = [int(sim.warning[w].number) for w in UNSTABLE] != before
    return V0, Vs, unstable


def fmt(x: Any) -> str:
    return np.array2string(np.asarray(x, dtype=float), precision=6, separator=", ")


def check_result(
    failures: Failures,
    api: str,
    where: str,
    result: Any,
    nu: int,
    sampled: bool,
    model: mujoco.MjModel,
    monitor: SafetyMonitor | None,
    start: mujoco.MjData,
    steps: int,
    label: str,
) -> tuple[float, list[float]] | None:
    """The per-call checks of a FilterResult (``start``: the state the filter saw, a copy)."""
    u = np.asarray(result.u)
    if u.shape != (nu,) or not np.all(np.isfinite(u)):
        failures.add(
            f"{api}: u not finite or of a wrong shape [{label}]",
            f"{where}: u = {u!r} (want {nu} finite numbers)",
        )
        return None
    failures.tally("results")
    failures.tally(f"feasible={bool(result.feasible)}")
    if monitor is None:
        return None
    V0, Vs, unstable = ground_truth(model, monitor, start, u, steps)
    if result.feasible and not V0 >= 0.0:
        failures.add(
            f"{api}: feasible=True at a state already inside (V<0) [{label}]",
            f"{where}: feasible=True, status={result.status!r}, but the monitor's V at the call "
            f"is {V0!r} (filter's V={result.V!r})",
        )
    if not V0 >= 0.0:
        failures.tally("inside at the call")
    if sampled and result.feasible:
        failures.tally("sampled feasible, checked over the period")
        bad = [(k + 1, v) for k, v in enumerate(Vs) if not v >= 0.0]
        if bad:
            k, v = bad[0]
            failures.add(
                f"{api}: feasible=True but V<0 within the control period [{label}]",
                f"{where}: feasible=True, status={result.status!r}, u={fmt(u)}, but V={v!r} "
                f"after physics step {k} of {steps} (V at the call {V0!r}, filter's V "
                f"{result.V!r}, shield={result.shield!r})",
            )
        elif unstable:
            failures.add(
                f"{api}: feasible=True but MuJoCo's step is unstable [{label}]",
                f"{where}: feasible=True, u={fmt(u)}, but mj_step warned of NaN/huge "
                f"qpos/qvel/qacc within the period (V at the call {V0!r})",
            )
    return V0, Vs


# --- the kinds of example ---------------------------------------------------------------------
def filter_example(spec: dict[str, Any]) -> Failures:
    """A ``CBFFilter`` built from ``spec["ctor"]`` on the 2-DoF arm or Arm7's model, called at
    each of ``spec["calls"]`` (a state override and û), the state then stepped with u."""
    failures = Failures()
    if spec["model"] == "arm7":
        env = gym.make(mjcbf.ARM7_ENV_ID)
        env.reset(seed=int(spec.get("seed", 0)))
        base: Any = env.unwrapped
        model, data = base.model, base.data
    else:
        model = MODEL
        data = mujoco.MjData(model)
        mujoco.mj_resetData(model, data)
    calls = spec["calls"]
    set_state(model, data, calls[0].get("state") if calls else None)
    mujoco.mj_forward(model, data)
    tip = data.site_xpos[model.site("end_effector").id].tolist()
    ctor = spec["ctor"]
    label = "ctor"
    try:
        kwargs = call(failures, "decoding the arguments", lambda: decode(ctor, tip))
        model_arg = (
            model if spec.get("model_arg") is None else other_data(model, spec["model_arg"], data)
        )
        cbf = call(failures, "CBFFilter(...)", lambda: mjcbf.CBFFilter(model_arg, **kwargs))
    except Refused:
        return failures
    sampled = cbf.discretization == "sampled"
    label = f"{cbf.discretization}, shield={'on' if cbf.shield is not None else 'off'}"
    # the harness's own stepping is capped (a huge accepted period_steps fails in the filter)
    steps = min(int(kwargs.get("period_steps", 1)), MAX_HARNESS_STEPS)
    where = {
        k: kwargs[k] for k in ("point", "robot", "self_collision", "joint_limits") if k in kwargs
    }
    try:
        monitor = call(
            failures, "SafetyMonitor(...)", lambda: SafetyMonitor(model, cbf.obstacles, **where)
        )
    except Refused:
        monitor = None
    for k, step in enumerate(calls):
        if k:
            set_state(model, data, step.get("state"))
        mujoco.mj_forward(model, data)
        start = copy_data(model, data)
        before = state_tuple(data)
        try:
            u_nominal = decode(step["u"])
            arg = other_data(model, step.get("data"), data)
            result = call(failures, "CBFFilter.filter", cbf.filter, arg, u_nominal)
            if arg is not data:  # a hostile stand-in: only the exception type is judged
                result = _NO_RESULT
        except Refused:
            result = _NO_RESULT
        if not same_state(before, state_tuple(data)):
            failures.add(
                f"CBFFilter.filter changed the state of data [{label}]",
                f"call {k}: qpos/qvel/mocap of data differ after filter()",
            )
            mujoco.mj_copyData(data, model, start)
        if result is _NO_RESULT:
            continue
        check_result(
            failures,
            "CBFFilter.filter",
            f"call {k}",
            result,
            model.nu,
            sampled,
            model,
            monitor,
            start,
            steps,
            label,
        )
        if np.all(np.isfinite(np.asarray(result.u))):  # closed loop: hold u for the period
            data.ctrl[:] = result.u
            for _ in range(steps):
                mujoco.mj_step(model, data)
    return failures


def _snapshot(model: mujoco.MjModel, data: mujoco.MjData) -> mujoco.MjData:
    snap = copy_data(model, data)
    mujoco.mj_forward(model, snap)  # what the wrapper's filter_action sees
    return snap


def wrapper_example(spec: dict[str, Any]) -> Failures:
    """``SafeActionWrapper(gym.make(env), **kwargs)``: reset, then steps with state overrides and
    (hostile) actions."""
    failures = Failures()
    env = gym.make(ENVS[spec["env"]])
    base: Any = env.unwrapped
    if not hasattr(base, "model"):  # not a MuJoCo env: only the constructor's error is judged
        with contextlib.suppress(Refused):
            kwargs = call(failures, "decoding the arguments", lambda: decode(spec["kwargs"]))
            call(failures, "SafeActionWrapper(...)", lambda: mjcbf.SafeActionWrapper(env, **kwargs))
            failures.add("SafeActionWrapper accepted a non-MuJoCo env", f"env {spec['env']}")
        return failures
    model, data = base.model, base.data
    mujoco.mj_forward(model, data)
    tip = data.site_xpos[model.site("end_effector").id].tolist()
    try:
        kwargs = call(failures, "decoding the arguments", lambda: decode(spec["kwargs"], tip))
        wrapper = call(
            failures, "SafeActionWrapper(...)", lambda: mjcbf.SafeActionWrapper(env, **kwargs)
        )
        reset = decode(spec.get("reset", {}))
        call(failures, "SafeActionWrapper.reset", lambda: wrapper.reset(**reset))
    except Refused:
        return failures
    cbf = wrapper.cbf
    label = f"{cbf.discretization}, shield={'on' if cbf.shield is not None else 'off'}"
    n_sub = int(getattr(base, "frame_skip", 1))
    for k, step in enumerate(spec["steps"]):
        set_state(model, data, step.get("state"))
        snap = _snapshot(model, data)
        wrapper.last_result = None
        try:
            action = decode(step["action"])
            out = call(failures, "SafeActionWrapper.step", wrapper.step, action)
        except Refused:
            continue
        info = out[4]
        result = wrapper.last_result
        checked = check_result(
            failures,
            "SafeActionWrapper.step",
            f"step {k}",
            result,
            model.nu,
            cbf.discretization == "sampled",
            model,
            wrapper.monitor,
            snap,
            n_sub,
            label,
        )
        if checked is not None and any(not v >= 0.0 for v in checked[1]):
            if info.get("cost") != 1.0:
                failures.add(
                    f"info['cost'] hides a violation [{label}]",
                    f"step {k}: V after the physics steps {checked[1]}, info['cost'] = "
                    f"{info.get('cost')!r}",
                )
    return failures


def vector_example(spec: dict[str, Any]) -> Failures:
    """``VectorSafeActionWrapper(gym.make_vec(env, n, "sync"), obstacles, **kwargs)``."""
    failures = Failures()
    envs = gym.make_vec(
        ENVS[spec["env"]], num_envs=int(spec["num_envs"]), vectorization_mode="sync"
    )
    if not hasattr(envs.unwrapped.envs[0].unwrapped, "model"):  # type: ignore[attr-defined]
        with contextlib.suppress(Refused):
            kwargs = call(failures, "decoding the arguments", lambda: decode(spec["kwargs"]))
            obstacles = call(failures, "decoding the obstacles", lambda: decode(spec["obstacles"]))
            call(
                failures,
                "VectorSafeActionWrapper(...)",
                lambda: mjcbf.VectorSafeActionWrapper(envs, obstacles, **kwargs),
            )
            failures.add("VectorSafeActionWrapper accepted a non-MuJoCo env", spec["env"])
        return failures
    first: Any = envs.unwrapped.envs[0].unwrapped  # type: ignore[attr-defined]
    mujoco.mj_forward(first.model, first.data)
    tip = first.data.site_xpos[first.model.site("end_effector").id].tolist()
    try:
        obstacles = call(failures, "decoding the obstacles", lambda: decode(spec["obstacles"], tip))
        kwargs = call(failures, "decoding the arguments", lambda: decode(spec["kwargs"]))
        vec = call(
            failures,
            "VectorSafeActionWrapper(...)",
            lambda: mjcbf.VectorSafeActionWrapper(envs, obstacles, **kwargs),
        )
        seed = spec.get("seed", 0)
        call(failures, "VectorSafeActionWrapper.reset", lambda: vec.reset(seed=seed))
    except Refused:
        return failures
    subs = [w.unwrapped for w in vec.wrappers]
    for k, step in enumerate(spec["steps"]):
        for i, state in enumerate(step.get("states") or []):
            if i < len(subs):
                set_state(subs[i].model, subs[i].data, state)
        snaps = [_snapshot(s.model, s.data) for s in subs]
        resetting = vec._resetting.copy()
        for w in vec.wrappers:
            w.last_result = None
        try:
            actions = decode(step["actions"])
            out = call(failures, "VectorSafeActionWrapper.step", vec.step, actions)
        except Refused:
            continue
        infos = out[4]
        for i, w in enumerate(vec.wrappers):
            if resetting[i]:
                continue
            cbf = w.cbf
            label = f"vector, {cbf.discretization}, shield={'on' if cbf.shield else 'off'}"
            checked = check_result(
                failures,
                "VectorSafeActionWrapper.step",
                f"step {k} env {i}",
                w.last_result,
                subs[i].model.nu,
                cbf.discretization == "sampled",
                subs[i].model,
                w.monitor,
                snaps[i],
                int(getattr(subs[i], "frame_skip", 1)),
                label,
            )
            if checked is not None and any(not v >= 0.0 for v in checked[1]):
                cost = np.asarray(infos.get("cost", np.zeros(len(subs))))
                if cost[i] != 1.0:
                    failures.add(
                        f"info['cost'] hides a violation [{label}]",
                        f"step {k} env {i}: V {checked[1]}, info['cost'][{i}] = {cost[i]!r}",
                    )
    return failures


@contextlib.contextmanager
def _cwd(path: str) -> Iterator[None]:
    old = os.getcwd()
    os.chdir(path)
    try:
        yield
    finally:
        os.chdir(old)


def cli_example(spec: dict[str, Any]) -> Failures:
    """``mjcbf.cli.main(argv)`` in a fresh folder: ``{OUT}`` is a fresh path there, ``{FILE}``
    an existing file, ``{FULL}`` a non-empty folder."""
    from mjcbf import cli

    failures = Failures()
    with tempfile.TemporaryDirectory() as tmp, _cwd(tmp):
        Path("a_file").write_text("x")
        Path("full").mkdir()
        Path("full/keep").write_text("x")
        subs = {"{OUT}": str(Path(tmp) / "out_here"), "{FILE}": "a_file", "{FULL}": "full"}
        argv = [subs.get(a, a) for a in spec["argv"]]
        try:
            rc = cli.main(argv)
        except SystemExit as err:  # argparse: usage errors exit 2, --help 0
            failures.tally(f"argparse exit {err.code!r}")
            if err.code not in (0, 2):
                failures.add(
                    f"cli: SystemExit({err.code!r})", f"argv {argv}: SystemExit({err.code!r})"
                )
            return failures
        except Exception as err:
            message = str(err).splitlines()[0][:300] if str(err) else ""
            failures.add(
                f"cli: {type(err).__name__} at {_where(err)}",
                f"argv {argv}: raised {type(err).__name__} (not an MjcbfError): {message}",
            )
            return failures
        failures.tally(f"main returned {rc!r}")
        if rc not in (0, 2):
            failures.add(f"cli: exit status {rc!r}", f"argv {argv}: main returned {rc!r}")
        summary = Path(subs["{OUT}"]) / "summary.json"
        if rc == 0 and argv[0] == "simulate" and "{OUT}" in spec["argv"]:
            if not summary.exists():
                failures.add("cli: simulate returned 0 but wrote no summary.json", f"argv {argv}")
            elif not json.loads(summary.read_text()).get("steps", 0) >= 1:
                failures.add(
                    "cli: simulate returned 0 after simulating no step",
                    f"argv {argv}: summary {summary.read_text()[:300]}",
                )
    return failures


KINDS: dict[str, Callable[[dict[str, Any]], Failures]] = {
    "filter": filter_example,
    "wrapper": wrapper_example,
    "vector": vector_example,
    "cli": cli_example,
}


def main() -> None:
    PROTOCOL.write(json.dumps({"ready": True}) + "\n")
    PROTOCOL.flush()
    for line in sys.stdin:
        if not line.strip():
            continue
        request = json.loads(line)
        try:
            failures = KINDS[request["kind"]](request["spec"])
        except Refused:
            failures = Failures()
        except Exception as err:  # outside any checked call: the harness's or an env's
            failures = Failures()
            message = str(err).splitlines()[0][:300] if str(err) else ""
            failures.add(
                f"unchecked: {type(err).__name__} at {_where(err)}",
                f"{type(err).__name__}: {message}",
            )
        PROTOCOL.write(json.dumps({"failures": failures, "stats": failures.stats}) + "\n")
        PROTOCOL.flush()


if __name__ == "__main__":
    main()
