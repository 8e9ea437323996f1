"""Hostile input (issue 12): every bad argument raises an ``MjcbfError`` that is also the matching
builtin (``TypeError`` for a wrong kind, ``ValueError`` for a wrong value), naming the argument,
what it got and what is valid, before anything is simulated; bools and complex numbers are not
numbers; huge normals normalize; an absurd control period is refused; OSQP filters pickle;
``run_scenario`` closes its env."""

from __future__ import annotations

import math
import pickle
import time
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
import pytest

from mjcbf import CBFFilter, HalfSpace, SafeActionWrapper, Sphere
from mjcbf.envs import TwoLinkArmEnv
from mjcbf.envs.model import ArmParameters, build_model
from mjcbf.envs.scenarios import Scenario, get_scenario
from mjcbf.errors import InvalidParameterError, InvalidTypeError, MjcbfError
from mjcbf.safety.geometry import Geom, Subtree
from mjcbf.safety.vector import VectorSafeActionWrapper
from mjcbf.validate import integer, positive, real, vector

MODEL = build_model(ArmParameters())  # ctrl-limited ±1: filters keep ctrl_bounds="auto"
OBSTACLE = Sphere((0.0, -2.0), 0.2)
TWO = [OBSTACLE, Sphere((1.5, -1.0), 0.2)]  # two rows: the multi-row solvers


def _refused(make: Callable[[], object], error: type[Exception], message: str) -> Exception:
    """``make()`` raises ``error``, an MjcbfError and the matching builtin, with ``message``."""
    with pytest.raises(error) as raised:
        make()
    err = raised.value
    assert isinstance(err, MjcbfError)
    assert isinstance(err, TypeError if error is InvalidTypeError else ValueError)
    assert message in str(err), str(err)
    return err


# --- 1. obstacle fields are named ----------------------------------------------------------------
@pytest.mark.parametrize(
    ("make", "error", "message"),
    [
        (lambda: Sphere("ab", 0.2), InvalidTypeError, "Sphere center must be 2 or 3 finite"),  # type: ignore[arg-type]
        (lambda: Sphere(None, 0.2), InvalidTypeError, "Sphere center must be"),  # type: ignore[arg-type]
        (lambda: Sphere((0, 0, 0, 0), 0.2), InvalidParameterError, "got (0, 0, 0, 0)"),
        (lambda: Sphere((0, math.nan), 0.2), InvalidParameterError, "Sphere center must be"),
        (lambda: Sphere((0, 0), "0.2"), InvalidTypeError, "Sphere radius must be a finite"),  # type: ignore[arg-type]
        (lambda: Sphere((0, 0), None), InvalidTypeError, "Sphere radius must be a finite"),  # type: ignore[arg-type]
        (lambda: HalfSpace("up", 0.0), InvalidTypeError, "HalfSpace normal must be 2 or 3"),  # type: ignore[arg-type]
        (lambda: HalfSpace((0, 1), "a"), InvalidTypeError, "HalfSpace offset must be a finite"),  # type: ignore[arg-type]
        (lambda: HalfSpace((0, 1), None), InvalidTypeError, "HalfSpace offset must be a finite"),  # type: ignore[arg-type]
        (lambda: HalfSpace((0, 1), math.inf), InvalidParameterError, "HalfSpace offset must be"),
        (lambda: Geom(3), InvalidTypeError, "Geom name must be a non-empty str"),  # type: ignore[arg-type]
        (lambda: Geom(""), InvalidParameterError, "Geom name must be a non-empty str"),
        (lambda: Subtree(None), InvalidTypeError, "Subtree body must be a non-empty str"),  # type: ignore[arg-type]
    ],
)
def test_obstacle_fields_are_named(
    make: Callable[[], object], error: type[Exception], message: str
) -> None:
    _refused(make, error, message)


def test_the_message_shows_what_was_given_and_what_is_valid() -> None:
    err = _refused(lambda: Sphere("ab", 0.2), InvalidTypeError, "")  # type: ignore[arg-type]
    assert str(err) == "Sphere center must be 2 or 3 finite numbers [m], got 'ab'"


# --- 2. filter and wrapper arguments of the wrong kind or value ---------------------------------
BAD_FILTER_ARGUMENTS = [
    ({"alpha": None}, InvalidTypeError, "alpha must be a gain > 0 [1/s] (a finite number) or an"),
    ({"alpha": "fast"}, InvalidTypeError, "extended class-K callable, got 'fast'"),
    ({"alpha": math.inf}, InvalidParameterError, "alpha must be a gain > 0"),
    ({"time_headway": None}, InvalidTypeError, "time_headway must be a finite number > 0 [s]"),
    ({"time_headway": "1.8"}, InvalidTypeError, "time_headway must be a finite number > 0"),
    ({"solver": None}, InvalidTypeError, "solver must be 'auto', 'osqp' or the name of a"),
    ({"solver": 3}, InvalidTypeError, "solver must be"),
    ({"discretization": None}, InvalidTypeError, "discretization must be one of continuous"),
    ({"discretization": "euler"}, InvalidParameterError, "discretization must be one of"),
    ({"shield": ["on"]}, InvalidTypeError, "shield must be one of auto, on, off, got ['on']"),
    ({"period_steps": None}, InvalidTypeError, "period_steps must be an integer in [1, 10000]"),
    ({"period_steps": "5"}, InvalidTypeError, "period_steps must be an integer"),
    ({"period_steps": 2.5}, InvalidParameterError, "period_steps must be an integer"),
    ({"period_steps": 0}, InvalidParameterError, "period_steps must be an integer"),
    ({"point": 3}, InvalidTypeError, "point must be a site or body name (str) or None, got 3"),
    ({"point": None, "robot": 3}, InvalidTypeError, "robot must be mjcbf.Subtree(body) or a"),
    ({"point": None, "robot": "link1"}, InvalidTypeError, "list of geom names, got 'link1'"),
    ({"point": None, "robot": ["g", 3]}, InvalidTypeError, "robot must be"),
    ({"self_collision": "no"}, InvalidTypeError, "self_collision must be True or False, got 'no'"),
    ({"joint_limits": 1}, InvalidTypeError, "joint_limits must be True or False, got 1"),
    ({"ctrl_bounds": 3}, InvalidTypeError, "ctrl_bounds must be 'auto', None or (lo, hi)"),
    ({"ctrl_bounds": ("a", "b")}, InvalidTypeError, "ctrl_bounds must be"),
    ({"ctrl_bounds": ([-1.0, -1.0],)}, InvalidParameterError, "ctrl_bounds must be"),
    ({"ctrl_bounds": np.array(3.0)}, InvalidTypeError, "ctrl_bounds must be"),
]


@pytest.mark.parametrize(("kwargs", "error", "message"), BAD_FILTER_ARGUMENTS)
def test_bad_filter_arguments_are_named(
    kwargs: dict[str, Any], error: type[Exception], message: str
) -> None:
    _refused(lambda: CBFFilter(MODEL, OBSTACLE, **kwargs), error, message)


@pytest.mark.parametrize(("kwargs", "error", "message"), BAD_FILTER_ARGUMENTS[::3])
def test_bad_wrapper_arguments_are_named(
    kwargs: dict[str, Any], error: type[Exception], message: str
) -> None:
    kwargs = {k: v for k, v in kwargs.items() if k != "period_steps"}  # the env's frame_skip
    if kwargs:
        _refused(lambda: SafeActionWrapper(TwoLinkArmEnv(), OBSTACLE, **kwargs), error, message)


def test_bad_obstacles_and_envs_are_invalid_types() -> None:
    _refused(lambda: CBFFilter(MODEL, 3), InvalidTypeError, "obstacles must be mjcbf.Sphere")  # type: ignore[arg-type]
    _refused(lambda: CBFFilter(MODEL, "ab"), InvalidTypeError, "obstacles must be")  # type: ignore[arg-type]
    _refused(lambda: CBFFilter(MODEL, [OBSTACLE, (0, 0)]), InvalidTypeError, "got tuple")  # type: ignore[list-item]
    _refused(lambda: SafeActionWrapper(None, OBSTACLE), InvalidTypeError, "env must be a gym")  # type: ignore[arg-type]
    _refused(
        lambda: SafeActionWrapper(gym.make("CartPole-v1"), OBSTACLE),
        InvalidTypeError,
        "needs a Box action space",
    )
    _refused(
        lambda: VectorSafeActionWrapper(TwoLinkArmEnv(), OBSTACLE),  # type: ignore[arg-type]
        InvalidTypeError,
        "VectorSafeActionWrapper needs a SyncVectorEnv",
    )


def test_the_vector_wrapper_refuses_unknown_and_bad_keywords() -> None:
    vec = gym.vector.SyncVectorEnv([TwoLinkArmEnv])
    try:
        _refused(
            lambda: VectorSafeActionWrapper(vec, OBSTACLE, alpah=1.0),
            InvalidTypeError,
            "keyword arguments must be those of SafeActionWrapper (point, time_headway, alpha",
        )
        _refused(
            lambda: VectorSafeActionWrapper(vec, OBSTACLE, alpha=None),
            InvalidTypeError,
            "alpha must be a gain > 0",
        )
    finally:
        vec.close()


def test_bad_scenarios_are_named() -> None:
    _refused(lambda: get_scenario(["paper"]), InvalidTypeError, "scenario must be")  # type: ignore[arg-type]
    _refused(lambda: Scenario("x", kp="0.1"), InvalidTypeError, "Scenario kp must be")  # type: ignore[arg-type]
    _refused(lambda: Scenario("x", q0=(0.0,)), InvalidParameterError, "Scenario q0 must be 2")  # type: ignore[arg-type]
    _refused(lambda: Scenario("x", gravity=-1.0), InvalidParameterError, "Scenario gravity")
    _refused(lambda: Scenario(None), InvalidTypeError, "Scenario name must be")  # type: ignore[arg-type]


# --- 3. bools and complex numbers are not numbers -----------------------------------------------
@pytest.mark.parametrize("value", [True, np.bool_(True), 1 + 0j, np.complex128(0.5), "1", None])
def test_bools_and_complex_numbers_are_not_numbers(value: object) -> None:
    _refused(lambda: positive("x", value), InvalidTypeError, "x must be a finite number > 0, got")
    _refused(lambda: real("y", value), InvalidTypeError, "y must be a finite number")
    _refused(lambda: integer("n", value, 1), InvalidTypeError, "n must be an integer >= 1")
    _refused(lambda: vector("v", [0.0, value], (2,)), InvalidTypeError, "v must be 2 finite")


def test_real_numbers_of_every_kind_are_accepted() -> None:
    for value in (2, 2.0, np.float32(2.0), np.int64(2), np.array(2.0)):
        assert positive("x", value) == 2.0
        assert integer("n", value, 1) == 2
    _refused(lambda: positive("x", 10**400), InvalidParameterError, "x must be a finite number")


def test_bool_and_complex_fields_are_refused() -> None:
    _refused(lambda: Sphere((0, 0), True), InvalidTypeError, "Sphere radius must be")
    _refused(lambda: Sphere((True, 0.0), 0.2), InvalidTypeError, "Sphere center must be")
    _refused(lambda: Sphere((0.0, 1j), 0.2), InvalidTypeError, "Sphere center must be")  # type: ignore[arg-type]
    _refused(lambda: Sphere(np.array([0.0, 2j]), 0.2), InvalidTypeError, "Sphere center")  # type: ignore[arg-type]
    _refused(lambda: HalfSpace((0, 1), True), InvalidTypeError, "HalfSpace offset must be")
    _refused(lambda: CBFFilter(MODEL, OBSTACLE, alpha=True), InvalidTypeError, "alpha must be")
    _refused(lambda: CBFFilter(MODEL, OBSTACLE, period_steps=True), InvalidTypeError, "period")
    bounds = (np.array([False, False]), np.array([True, True]))
    _refused(lambda: CBFFilter(MODEL, OBSTACLE, ctrl_bounds=bounds), InvalidTypeError, "ctrl_b")
    _refused(
        lambda: CBFFilter(MODEL, OBSTACLE, ctrl_bounds=([0j, 0j], [1, 1])),  # type: ignore[list-item]
        InvalidTypeError,
        "ctrl_bounds must be",
    )


# --- 4. a huge normal normalizes -----------------------------------------------------------------
@pytest.mark.parametrize("scale", [1e200, 1e-200, 1.0])
def test_huge_and_tiny_normals_normalize(scale: float) -> None:
    plane = HalfSpace((scale, scale), 0.5)
    np.testing.assert_allclose(plane.normal, (1 / math.sqrt(2), 1 / math.sqrt(2)), rtol=1e-15)
    assert plane.offset == 0.5


@pytest.mark.parametrize("normal", [(0.0, 0.0), (0.0, 0.0, 0.0), (math.inf, 1.0), (1.0, -math.nan)])
def test_zero_or_non_finite_normals_are_refused(normal: tuple[float, ...]) -> None:
    _refused(lambda: HalfSpace(normal, 0.0), InvalidParameterError, "HalfSpace normal must be")


# --- 5. the control period is bounded ------------------------------------------------------------
def test_an_absurd_control_period_is_refused_at_once() -> None:
    tic = time.perf_counter()
    err = _refused(
        lambda: CBFFilter(MODEL, OBSTACLE, discretization="sampled", period_steps=10**7),
        InvalidParameterError,
        "period_steps must be an integer in [1, 10000] (physics steps per control period",
    )
    assert "got 10000000" in str(err)
    assert time.perf_counter() - tic < 1.0
    assert CBFFilter(MODEL, OBSTACLE, discretization="sampled", period_steps=10_000).period == 10.0
    assert CBFFilter(MODEL, OBSTACLE, discretization="sampled", period_steps=5.0).period == 0.005  # type: ignore[arg-type]


def test_a_wrapper_refuses_an_env_with_an_absurd_frame_skip() -> None:
    env = TwoLinkArmEnv()
    env.frame_skip = 10**7
    _refused(
        lambda: SafeActionWrapper(env, OBSTACLE),
        InvalidParameterError,
        "the env's frame_skip (the filter's period_steps) must be an integer in [1, 10000]",
    )


# --- 6. OSQP filters pickle ----------------------------------------------------------------------
def _state(q: np.ndarray, qd: np.ndarray) -> mujoco.MjData:
    data = mujoco.MjData(MODEL)
    data.qpos[:], data.qvel[:] = q, qd
    mujoco.mj_forward(MODEL, data)
    return data


def test_an_osqp_filter_pickles_and_gives_the_same_answers() -> None:
    cbf = CBFFilter(MODEL, TWO, solver="osqp", alpha=5.0)
    rng = np.random.default_rng(3)
    states = [
        (rng.uniform(-np.pi, np.pi, 2), rng.uniform(-2, 2, 2), rng.uniform(-1, 1, 2))
        for _ in range(40)
    ]
    for q, qd, u in states[:5]:  # the original has warm-started answers to forget
        cbf.filter(_state(q, qd), u)
    copy = pickle.loads(pickle.dumps(cbf))
    solved_by_osqp = 0
    for q, qd, u in states:
        a, b = cbf.filter(_state(q, qd), u), copy.filter(_state(q, qd), u)
        assert (a.status, a.solver) == (b.status, b.solver)
        np.testing.assert_allclose(a.u, b.u, atol=1e-6)
        solved_by_osqp += a.solver == "osqp"
    assert solved_by_osqp > 0  # the OSQP problem itself was used (not only the "nominal" path)


def test_a_wrapper_with_osqp_pickles_and_steps_like_the_original() -> None:
    wrapped = SafeActionWrapper(TwoLinkArmEnv(), TWO, solver="osqp", discretization="continuous")
    wrapped.reset(seed=0, options={"scenario": "paper"})
    copy = pickle.loads(pickle.dumps(wrapped))
    action = np.array([1.0, 1.0])  # the filter changes it from the first step on
    for _ in range(30):
        obs_a, _, _, _, info_a = wrapped.step(action)
        obs_b, _, _, _, info_b = copy.step(action)
        np.testing.assert_allclose(obs_a, obs_b, atol=1e-9)
        assert info_a["cbf"]["status"] == info_b["cbf"]["status"] == "filtered"
        assert wrapped.last_result is not None and copy.last_result is not None
        assert wrapped.last_result.solver == copy.last_result.solver == "osqp"


# --- 7. run_scenario closes its env --------------------------------------------------------------
def _count_closes(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    closed: list[int] = []
    original = TwoLinkArmEnv.close

    def close(self: TwoLinkArmEnv) -> None:
        closed.append(id(self))
        original(self)

    monkeypatch.setattr(TwoLinkArmEnv, "close", close)
    return closed


@pytest.mark.parametrize("filtered", [True, False])
def test_run_scenario_closes_its_env(monkeypatch: pytest.MonkeyPatch, filtered: bool) -> None:
    from mjcbf.simulate import RunConfig, run_scenario

    closed = _count_closes(monkeypatch)
    run = run_scenario(RunConfig(duration=0.003, filtered=filtered), progress=False)
    assert closed == [id(run.env)]
    assert run.env.data.qpos.shape == (2,)  # model and data stay readable for figures and video


def test_run_scenario_closes_its_env_when_the_run_fails(monkeypatch: pytest.MonkeyPatch) -> None:
    from mjcbf.safety.controllers import PDController
    from mjcbf.simulate import RunConfig, run_scenario

    closed = _count_closes(monkeypatch)

    def broken(self: PDController, data: mujoco.MjData) -> np.ndarray:
        raise RuntimeError("a broken controller")

    monkeypatch.setattr(PDController, "__call__", broken)
    with pytest.raises(RuntimeError, match="a broken controller"):
        run_scenario(RunConfig(duration=0.003), progress=False)
    assert len(closed) == 1


def test_run_scenario_refuses_a_bad_config_before_building_anything(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from mjcbf.simulate import RunConfig, run_scenario

    closed = _count_closes(monkeypatch)
    _refused(lambda: run_scenario("paper"), InvalidTypeError, "config must be a mjcbf")  # type: ignore[arg-type]
    _refused(
        lambda: run_scenario(RunConfig(filtered="yes")),  # type: ignore[arg-type]
        InvalidTypeError,
        "config.filtered must be True or False, got 'yes'",
    )
    assert closed == []
