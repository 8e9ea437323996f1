"""Issue 12: the checks of each call (threads, whose data) and what the wrapper measures."""

from __future__ import annotations

import copy
import json
import pickle
import subprocess
import sys
import textwrap
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import mjcbf
from mjcbf import SafeActionWrapper, Sphere
from mjcbf.envs.model import ArmParameters, build_model
from mjcbf.envs.two_link_arm import TwoLinkArmEnv
from mjcbf.errors import (
    FrozenAttributeError,
    InvalidActionError,
    InvalidParameterError,
    InvalidTypeError,
    MjcbfError,
    UnsupportedModelError,
)
from mjcbf.safety import CBFFilter

OBSTACLE = Sphere((0.0, -2.0), 0.2)

# Two threads share one filter (and, separately, each has its own) for one fixed input. Every
# answer must equal the single-threaded one; a call that overlaps another raises
# ConcurrentUseError. The switch interval is tiny so that the threads interleave inside calls.
_THREADS = textwrap.dedent(
    """
    import json, sys, threading, time
    import mujoco, numpy as np
    from mjcbf.envs.model import ArmParameters, build_model
    from mjcbf.errors import ConcurrentUseError
    from mjcbf.safety import CBFFilter, Sphere

    sys.setswitchinterval(1e-6)
    model = build_model(ArmParameters(gear=40.0))
    kwargs = json.loads(sys.argv[1])
    make = lambda: CBFFilter(model, [Sphere((0.0, -2.0), 0.2), Sphere((1.2, -1.2), 0.2)], **kwargs)

    def state():
        d = mujoco.MjData(model)
        d.qpos[:], d.qvel[:] = (-np.pi / 2 - 0.35, 0.1), (1.0, -0.3)
        mujoco.mj_forward(model, d)
        return d

    u = np.array([-1.0, 0.7])
    # each thread resets its filter before each call, so a shared one may answer with another
    # thread's call since the last reset (the sampled rows are linearized at the last answer)
    first = make()
    refs = [first.filter(state(), u).u for _ in range(2)]
    counts = {"ok": 0, "busy": 0, "wrong": 0}
    lock = threading.Lock()

    def work(cbf, n):
        d, ok, deadline = state(), 0, time.monotonic() + 120.0
        while ok < n and time.monotonic() < deadline:
            try:
                cbf.reset()
                r = cbf.filter(d, u)
                key = "ok" if any(np.array_equal(r.u, ref) for ref in refs) else "wrong"
            except ConcurrentUseError:
                key = "busy"
                time.sleep(1e-5)  # let the thread inside finish
            ok += key != "busy"
            with lock:
                counts[key] += 1

    n = int(sys.argv[2])
    for filters in ([make()] * 2, [make(), make()]):  # one shared, then one per thread
        threads = [threading.Thread(target=work, args=(f, n)) for f in filters]
        [t.start() for t in threads]
        [t.join() for t in threads]
        print(json.dumps(counts))
        counts = {"ok": 0, "busy": 0, "wrong": 0}
    """
)


@pytest.mark.parametrize(
    ("kwargs", "n"),
    [
        ({"discretization": "sampled", "period_steps": 5}, 100),  # the shield's scratch data
        ({"discretization": "continuous"}, 2000),  # the compiled rows and DAQP's workspace
    ],
)
def test_one_filter_serves_one_thread_at_a_time(kwargs: dict[str, Any], n: int) -> None:
    """Before issue 12 the shared sampled filter crashed or gave 8-49 different answers for one
    input, the continuous one about 1 % wrong answers. Now every answer is right, an overlapping
    call raises ConcurrentUseError, and one filter per thread needs no care at all."""
    out = subprocess.run(
        [sys.executable, "-c", _THREADS, json.dumps(kwargs), str(n)],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    shared, own = (json.loads(line) for line in out.stdout.splitlines())
    assert shared["wrong"] == 0 and shared["ok"] == 2 * n
    assert shared["busy"] > 0  # the threads did overlap, and the overlap was refused
    assert own == {"ok": 2 * n, "busy": 0, "wrong": 0}


def test_data_of_another_model_is_refused_but_a_pickled_copy_is_accepted() -> None:
    import pickle

    model = build_model(ArmParameters(gravity=9.81))
    cbf = CBFFilter(model, [OBSTACLE])
    other = build_model(ArmParameters(gravity=9.81, l2=0.8))  # the same nv, another arm
    with pytest.raises(InvalidParameterError, match="data belongs to another model"):
        cbf.filter(mujoco.MjData(other), np.zeros(2))
    with pytest.raises(InvalidTypeError, match=r"data must be the mujoco\.MjData"):
        cbf.filter(None, np.zeros(2))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    # a pickled (model, data) pair: data.model is an equal copy, not the same object
    twin, twin_data = pickle.loads(pickle.dumps((cbf, data)))
    assert twin_data.model is not twin.model
    np.testing.assert_array_equal(
        twin.filter(twin_data, np.array([0.3, -0.2])).u, cbf.filter(data, np.array([0.3, -0.2])).u
    )


def test_the_obstacles_of_a_filter_cannot_be_reassigned() -> None:
    """Before issue 12 ``wrapper.cbf.obstacles = [...]`` was silently ignored."""
    env = gym.make("mjcbf/TwoLinkArm-v0")
    wrapped = SafeActionWrapper(env, [OBSTACLE])
    with pytest.raises(FrozenAttributeError, match=r"mjcbf.Geom\(name\)"):
        wrapped.cbf.obstacles = (Sphere((1.0, 1.0), 0.2),)
    assert wrapped.cbf.obstacles == (OBSTACLE,)
    env.close()


def test_the_time_headway_of_a_filter_cannot_be_reassigned() -> None:
    """Assigning ``cbf.tau_d`` once changed the continuous rows but not the sampled-data
    prediction or the compiled several-rows kernel, which keep the τ_d they were built with."""
    env = gym.make("mjcbf/TwoLinkArm-v0")
    wrapped = SafeActionWrapper(env, [OBSTACLE], time_headway=0.5)
    with pytest.raises(FrozenAttributeError, match="time_headway="):
        wrapped.cbf.tau_d = 1.0
    assert wrapped.cbf.tau_d == 0.5
    env.close()


def test_alpha_and_the_bounds_of_a_filter_cannot_be_reassigned_or_written() -> None:
    """Assigning ``cbf.alpha`` or ``cbf.bounds``, or writing into the bounds' arrays, once
    changed some paths and not others (the conditions and the compiled kernels keep copies made
    at construction). The caller's own arrays stay writable."""
    model = build_model(ArmParameters(gear=40.0))
    lo, hi = np.array([-0.5, -0.5]), np.array([0.5, 0.5])
    cbf = CBFFilter(model, [OBSTACLE], alpha=2.0, ctrl_bounds=(lo, hi))
    alpha = cbf.alpha
    with pytest.raises(FrozenAttributeError, match="alpha="):
        cbf.alpha = lambda h: 10.0 * h
    with pytest.raises(FrozenAttributeError, match="ctrl_bounds="):
        cbf.bounds = None
    with pytest.raises(FrozenAttributeError, match="alpha="):
        cbf.alpha.gain = 50.0  # type: ignore[attr-defined]
    assert cbf.alpha is alpha and cbf.alpha(0.5) == 1.0
    with pytest.raises(FrozenAttributeError, match="time_headway="):
        del cbf.tau_d
    # read-only in the filter and in its copies (pickling does not keep NumPy's flag)
    for each in (cbf, copy.deepcopy(cbf), pickle.loads(pickle.dumps(cbf))):
        assert each.bounds is not None
        for side in each.bounds:
            with pytest.raises(ValueError, match="read-only"):
                side[0] = 10.0
        assert each.bounds[0].tolist() == [-0.5, -0.5] and each.bounds[1].tolist() == [0.5, 0.5]
    lo[0] = -0.25  # the caller's array: still its own, and the filter keeps its copy
    assert cbf.bounds is not None and cbf.bounds[0][0] == -0.5


def test_unbounded_or_wider_bounds_on_a_ctrl_limited_model_are_refused() -> None:
    """MuJoCo clamps ctrl to the ctrlrange: before issue 12, ctrl_bounds=None there reported
    every step feasible while the clamped arm entered the obstacle."""
    model = build_model()
    with pytest.raises(InvalidParameterError, match="ctrl_bounds='auto'"):
        CBFFilter(model, [OBSTACLE], ctrl_bounds=None)
    with pytest.raises(InvalidParameterError, match="wider than its ctrlrange"):
        CBFFilter(model, [OBSTACLE], ctrl_bounds=([-2.0, -1.0], [1.0, 1.0]))
    free = build_model(ArmParameters(ctrl_limited=False))
    assert CBFFilter(free, [OBSTACLE], ctrl_bounds=None).bounds is None


def _dive(env: gym.Env[Any, Any]) -> None:
    """Put the paper arm's tip just outside the obstacle, swinging into it at 3 rad/s."""
    base = env.unwrapped
    assert isinstance(base, TwoLinkArmEnv)
    base.set_state(np.array([-np.pi / 2 + 0.1, 0.0]), np.array([-3.0, 0.0]))


def test_the_cost_survives_copies_and_rewrapping() -> None:
    """frame_skip 20: the tip dives into the obstacle within one env step. Before issue 12 a
    ``copy.copy`` of the wrapper reported cost 0 (its own V record was never written)."""

    def wrap(env: gym.Env[Any, Any]) -> SafeActionWrapper:
        # the filter guards a far obstacle: the dive into OBSTACLE goes through unfiltered
        return SafeActionWrapper(
            env, [Sphere((0.0, 2.5), 0.2)], discretization="continuous", shield="off"
        )

    def costs(wrapper: SafeActionWrapper) -> float:
        wrapper.reset(seed=0, options={"scenario": "paper"})
        _dive(wrapper)
        return float(wrapper.step(np.zeros(2))[4]["cost"])

    inner = SafeActionWrapper(
        TwoLinkArmEnv(frame_skip=20), [OBSTACLE], discretization="continuous", shield="off"
    )
    for wrapper in (
        inner,
        copy.copy(inner),
        copy.deepcopy(inner),
        wrap(inner),  # around another SafeActionWrapper: the inner one's cost is kept
        wrap(gym.wrappers.TimeLimit(inner, 100)),
    ):
        assert costs(wrapper) == 1.0, wrapper


class _Stepper(gym.Env[np.ndarray, np.ndarray]):
    """A MuJoCo env that is not a Gymnasium MujocoEnv: it steps its physics itself."""

    def __init__(
        self, frame_skip: int = 1, hidden_steps: int = 0, resets_after: float | None = None
    ) -> None:
        self.model = build_model(ArmParameters(gear=40.0))
        self.data = mujoco.MjData(self.model)
        self.frame_skip, self.hidden_steps = frame_skip, hidden_steps
        self.resets_after = resets_after  # [s] reset within the step once data.time passes it
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float64)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (4,), np.float64)

    def _obs(self) -> np.ndarray:
        return np.concatenate([self.data.qpos, self.data.qvel])

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = (0.5, 0.3)
        mujoco.mj_forward(self.model, self.data)
        return self._obs(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self.data.ctrl[:] = action
        mujoco.mj_step(self.model, self.data, nstep=1 + self.hidden_steps)
        if self.resets_after is not None and self.data.time > self.resets_after:
            self.reset()  # as a same-step autoreset does, before the wrapper measures
        return self._obs(), 0.0, False, False, {}


def test_an_env_whose_physics_steps_cannot_be_watched_is_refused() -> None:
    """Before issue 12 only the end of such an env's step was checked."""
    with pytest.raises(UnsupportedModelError, match="frame_skip=4 but is not a Gymnasium"):
        SafeActionWrapper(_Stepper(frame_skip=4), [OBSTACLE])
    one = SafeActionWrapper(_Stepper(), [OBSTACLE])  # one physics step per env step: measured
    one.reset(seed=0)
    assert one.step(np.zeros(2))[4]["cost"] == 0.0
    hidden = SafeActionWrapper(_Stepper(hidden_steps=3), [OBSTACLE])
    hidden.reset(seed=0)
    with pytest.raises(UnsupportedModelError, match="more than the 1 physics step"):
        hidden.step(np.zeros(2))
    reset = SafeActionWrapper(_Stepper(resets_after=0.0025), [OBSTACLE])
    reset.reset(seed=0)
    reset.step(np.zeros(2))
    reset.step(np.zeros(2))
    with pytest.raises(UnsupportedModelError, match="reset within its step"):
        reset.step(np.zeros(2))  # time 0.002 -> 0.003 -> reset to 0
    # an episode of one step: time 0 -> 0.001 -> 0, so no time has passed (second review)
    single = SafeActionWrapper(_Stepper(resets_after=0.0), [OBSTACLE])
    single.reset(seed=0)
    with pytest.raises(UnsupportedModelError, match="reset within its step"):
        single.step(np.zeros(2))


def test_a_randomized_obstacle_is_followed_as_a_model_geom() -> None:
    """``randomize_obstacle=True``: the env's ``obstacles`` is its geom, so the filter guards
    the obstacle where the env put it. Before issue 12 it was the Sphere of the construction,
    and a PD run into the moved obstacle gave thousands of violating physics steps."""
    env = gym.make("mjcbf/TwoLinkArm-v0", randomize_obstacle=True, frame_skip=5)
    base = env.unwrapped
    assert isinstance(base, TwoLinkArmEnv)
    assert base.obstacles == (mjcbf.Geom("obstacle_geom"),)
    wrapped = SafeActionWrapper(env, base.obstacles)
    violations = 0
    for seed in range(3):
        wrapped.reset(seed=seed)
        centre = base.obstacle_center
        reach = float(np.clip((centre @ centre - 2.0) / 2.0, -1.0, 1.0))
        elbow = float(np.arccos(reach))  # the reference pose puts the tip at the centre
        base.reference = np.array([np.arctan2(centre[1], centre[0]) - elbow / 2.0, elbow])
        for _ in range(200):
            u = np.clip(2.0 * (base.reference - base.data.qpos) - 0.5 * base.data.qvel, -1, 1)
            info = wrapped.step(u)[4]
            assert info["cbf"]["feasible"]
            violations += info["violation_steps"]
    assert violations == 0
    env.close()


def test_constraint_forces_are_reported_in_their_own_field() -> None:
    """A joint at its limit: MuJoCo's constraint force acts on the robot, which the continuous
    rows leave out; it is reported in ``constraint_force`` (0.0 where none acts)."""
    xml = """<mujoco><option timestep="0.002"/><worldbody>
      <body><joint name="j" type="hinge" axis="0 0 1" range="-0.5 0.5" limited="true"/>
        <geom type="capsule" fromto="0 0 0 1 0 0" size="0.05" mass="1"/>
        <site name="tip" pos="1 0 0"/></body></worldbody>
      <actuator><motor joint="j" ctrlrange="-1 1"/></actuator></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    cbf = CBFFilter(model, [Sphere((0.0, 1.0, 0.0), 0.1)], point="tip")
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    assert cbf.filter(data, np.zeros(1)).constraint_force == 0.0
    data.qpos[0], data.ctrl[0] = 0.52, 1.0  # beyond the limit, pushed further
    mujoco.mj_forward(model, data)
    assert data.nefc > 0
    force = cbf.filter(data, np.zeros(1)).constraint_force
    assert force == pytest.approx(float(np.abs(data.qfrc_constraint).max())) and force > 0.1


def test_every_error_of_the_guard_is_an_mjcbf_error() -> None:
    for err in (FrozenAttributeError, InvalidTypeError, UnsupportedModelError):
        assert issubclass(err, MjcbfError)


def test_an_unstable_state_is_never_certified_twice() -> None:
    """MuJoCo's reset of unstable data clears its warnings and counts one again, so a count
    compared with the one before a rollout missed every instability after the first (found by
    tests/test_fuzz.py): the second ``certify`` of the same state said "certified"."""
    model = build_model(ArmParameters(gear=40.0))
    cbf = CBFFilter(model, [OBSTACLE], discretization="sampled", period_steps=5)
    data = mujoco.MjData(model)
    data.qpos[:], data.qvel[:] = (-2.88, 1.0), (0.0, 3.3e5)
    mujoco.mj_forward(model, data)
    for _ in range(3):
        certificate = cbf.certify(data)
        assert not certificate.certified and certificate.reason == "unstable"
    data.qpos[:], data.qvel[:] = (1e11, 0.0), (0.0, 0.0)  # at rest, but beyond mjMAXVAL
    mujoco.mj_forward(model, data)
    assert cbf.certify(data).reason == "unstable"
    result = cbf.filter(data, np.zeros(2))
    assert not result.feasible and np.all(np.isfinite(result.u))


def test_a_copied_gymnasium_env_is_followed_by_its_wrapper() -> None:
    """Gymnasium's MuJoCo envs pickle as their constructor arguments and are rebuilt. Before the
    review of issue 12, a deep-copied or unpickled wrapper kept filtering and measuring its own
    frozen copy of the old data (V never changed) and watched no physics step of the new env."""
    import pickle

    env = gym.make("Reacher-v5")
    wrapper = SafeActionWrapper(env, [Sphere((0.1, 0.1, 0.01), 0.02)], point="fingertip")
    wrapper.reset(seed=0)
    for twin in (copy.deepcopy(wrapper), pickle.loads(pickle.dumps(wrapper))):
        base = twin.unwrapped
        assert twin.data is base.data and twin.cbf.model is base.model  # type: ignore[union-attr]
        assert "_step_mujoco_simulation" in base.__dict__  # the watcher is on the new env
        twin.reset(seed=0)
        distances = {twin.step(np.array([1.0, -1.0]))[4]["cbf"]["V"] for _ in range(5)}
        assert len(distances) == 5
    # an env pickled as it is keeps its model; the data's own snapshot of it is adopted
    arm = gym.make("mjcbf/TwoLinkArm-v0", randomize_obstacle=True)
    twin = pickle.loads(pickle.dumps(SafeActionWrapper(arm, arm.unwrapped.obstacles)))  # type: ignore[attr-defined]
    twin.reset(seed=1)  # changes the model's geom_size, which data.model's snapshot keeps
    assert twin.step(np.zeros(2))[4]["cbf"]["feasible"]


def test_float32_action_bounds_are_the_ctrlrange() -> None:
    """An env's float32 action space rounds a ctrlrange of ±0.4 outwards by 6e-9: given as
    ctrl_bounds it is the ctrlrange (the first version of the check refused it)."""
    env = gym.make("Humanoid-v5")
    space = env.action_space
    assert isinstance(space, gym.spaces.Box)
    cbf = CBFFilter(
        env.unwrapped.model,  # type: ignore[attr-defined]
        [Sphere((1.0, 0.0, 1.0), 0.1)],
        point="right_lower_arm",
        ctrl_bounds=(space.low, space.high),
    )
    assert cbf.bounds is not None
    np.testing.assert_array_equal(cbf.bounds[1], env.unwrapped.model.actuator_ctrlrange[:, 1])  # type: ignore[attr-defined]
    env.close()


def test_certify_refuses_a_changed_timestep() -> None:
    model = build_model(ArmParameters(gear=40.0))
    cbf = CBFFilter(model, [OBSTACLE], discretization="sampled")
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    assert cbf.certify(data).certified
    model.opt.timestep = 0.002
    with pytest.raises(InvalidParameterError, match="build a new filter"):
        cbf.certify(data)


def test_a_nominal_ctrl_mujoco_would_zero_is_refused() -> None:
    """MuJoCo zeroes a ctrl beyond ±1e10 (mjMAXVAL): before, an unbounded filter passed
    û = (1e300, -1e300) as "nominal" and feasible, and the sampled one predicted with zeros."""
    free = build_model(ArmParameters(ctrl_limited=False, gravity=9.81))
    data = mujoco.MjData(free)
    data.qpos[:], data.qvel[:] = (-np.pi / 2 - 0.3, 0.1), (1.0, 0.0)
    mujoco.mj_forward(free, data)
    for kwargs in ({}, {"discretization": "sampled"}, {"obstacles": [OBSTACLE, OBSTACLE]}):
        obstacles = kwargs.pop("obstacles", [OBSTACLE])
        cbf = CBFFilter(free, obstacles, ctrl_bounds=None, **kwargs)  # type: ignore[arg-type]
        with pytest.raises(InvalidActionError, match=r"within ±1e\+10 \(MuJoCo zeroes"):
            cbf.filter(data, np.array([1e300, -1e300]))


def test_states_and_answers_mujoco_would_not_apply_are_never_feasible() -> None:
    """Second review of issue 12: the paper's one-row path certified a state beyond mjMAXVAL
    (MuJoCo resets it at its next step), and an unbounded filter called an answer beyond ±1e10
    (MuJoCo zeroes that ctrl) feasible."""
    bounded = build_model(ArmParameters(gravity=9.81))
    data = mujoco.MjData(bounded)
    data.qpos[:] = (1e11, 0.0)
    mujoco.mj_forward(bounded, data)
    result = CBFFilter(bounded, [OBSTACLE]).filter(data, np.zeros(2))
    assert not result.feasible and np.all(np.isfinite(result.u))
    free = build_model(ArmParameters(gravity=9.81, ctrl_limited=False))
    data = mujoco.MjData(free)
    data.qpos[:], data.qvel[:] = (1.96246118, 1.05488025), (1.83365453, 1.70285831)
    mujoco.mj_forward(free, data)
    cbf = CBFFilter(free, [OBSTACLE], ctrl_bounds=None)
    result = cbf.filter(data, np.array([9.30350705e9, 6.23573370e9]))
    assert np.max(np.abs(result.u)) > 1e10 and not result.feasible
