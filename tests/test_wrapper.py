"""SafeActionWrapper: stub env, bad actions, names, make_vec, Gymnasium's Reacher-v5."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium import spaces

import mjcbf
from mjcbf import HalfSpace, SafeActionWrapper, Sphere
from mjcbf.envs import TwoLinkArmEnv
from mjcbf.envs.model import ArmParameters, build_model
from mjcbf.errors import InvalidActionError, UnknownNameError

OBSTACLE = Sphere((0.0, -2.0), 0.2)


class RecordingArmEnv(gym.Env[np.ndarray, np.ndarray]):
    """A stub MuJoCo env: it records every action it receives and steps the arm once."""

    def __init__(self, limited: bool = True) -> None:
        self.model = build_model(ArmParameters())
        if not limited:  # the paper's setting: no torque limit
            self.model.actuator_ctrllimited[:] = 0
        self.data = mujoco.MjData(self.model)
        bound = 1.0 if limited else 1e3
        self.action_space = spaces.Box(-bound, bound, (2,), dtype=np.float64)
        self.observation_space = spaces.Box(-np.inf, np.inf, (4,), dtype=np.float64)
        self.received: list[np.ndarray] = []

    def _obs(self) -> np.ndarray:
        return np.concatenate([self.data.qpos, self.data.qvel])

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
        super().reset(seed=seed)
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = [-np.pi / 2 + 0.25, 0.0]  # tip 0.3 m from the obstacle surface
        self.data.qvel[:] = [-0.05, 0.0]  # swinging into it, h̃ = +0.12 m: inside the safe set
        mujoco.mj_forward(self.model, self.data)
        return self._obs(), {}

    def step(self, action: np.ndarray) -> Any:
        self.received.append(np.array(action))
        self.data.ctrl[:] = action
        mujoco.mj_step(self.model, self.data)
        return self._obs(), 0.0, False, False, {}


def test_stub_env_receives_the_filtered_action() -> None:
    env = RecordingArmEnv()
    wrapped = SafeActionWrapper(env, [OBSTACLE])
    wrapped.reset(seed=0)
    nominal = np.array([-1.0, -1.0])  # full torque, the elbow bending the tip into the obstacle
    _, _, _, _, info = wrapped.step(nominal)
    assert len(env.received) == 1
    np.testing.assert_array_equal(env.received[0], wrapped.last_result.u)  # type: ignore[union-attr]
    assert info["cbf"]["active"] and info["cbf"]["correction"] > 0.01
    np.testing.assert_array_equal(info["cbf"]["nominal_action"], nominal)
    np.testing.assert_array_equal(info["cbf"]["action"], env.received[0])
    assert set(info["cbf"]) >= {
        "h",
        "V",
        "active",
        "correction",
        "feasible",
        "status",
        "nominal_action",
    }
    assert info["cost"] == 0.0


@pytest.mark.parametrize("discretization", ["sampled", "continuous"])
def test_without_torque_limits_a_nominal_pushing_in_never_gets_in(discretization: str) -> None:
    # The paper's setting (unbounded torque): a stiff, damped task-space PD that drives the tip
    # to the obstacle's centre (50 N/m, 20 N s/m), for 2 s.
    env = RecordingArmEnv(limited=False)
    wrapped = SafeActionWrapper(env, [OBSTACLE], discretization=discretization)
    assert wrapped.cbf.bounds is not None  # only the action space (±1000) bounds it
    np.testing.assert_array_equal(wrapped.cbf.bounds[1], [1e3, 1e3])
    wrapped.reset(seed=0)
    monitor = mjcbf.safety.SafetyMonitor(env.model, [OBSTACLE], "end_effector")
    jac = np.zeros((3, 2))
    for _ in range(2000):
        mujoco.mj_jacSite(env.model, env.data, jac, None, 0)
        towards = np.array([0.0, -2.0, 0.0]) - env.data.site_xpos[0]
        force = 50.0 * towards - 20.0 * jac @ env.data.qvel
        push = jac.T @ force / 100.0  # ctrl = τ / gear
        _, _, _, _, info = wrapped.step(push)
        assert info["cbf"]["feasible"] and info["cost"] == 0.0
        assert monitor.distance(env.data) >= 0.0
    # approaching as h̃ = 0 allows (V ∝ exp(−t/τ_d)), not kept far away: 0.30 m → < 0.15 m
    assert info["cbf"]["V"] < 0.15


@pytest.mark.parametrize(
    ("action", "message"),
    [
        (np.array([np.nan, 0.0]), "action must be finite (no NaN or inf), got [nan, 0.0]"),
        (np.array([np.inf, 0.0]), "action must be finite (no NaN or inf), got [inf, 0.0]"),
        (np.zeros(3), "action must have shape (2,), got shape (3,)"),
        ("left", "action must be numeric, got 'left'"),
    ],
)
def test_bad_actions_are_rejected_before_touching_the_simulation(action: Any, message: str) -> None:
    env = RecordingArmEnv()
    wrapped = SafeActionWrapper(env, [OBSTACLE])
    wrapped.reset(seed=0)
    before = (env.data.qpos.copy(), env.data.qvel.copy(), env.data.ctrl.copy(), env.data.time)
    with pytest.raises(InvalidActionError) as err:
        wrapped.step(action)
    assert str(err.value) == message
    assert env.received == []
    np.testing.assert_array_equal(env.data.qpos, before[0])
    np.testing.assert_array_equal(env.data.qvel, before[1])
    np.testing.assert_array_equal(env.data.ctrl, before[2])
    assert env.data.time == before[3]


def test_actions_are_clipped_to_the_action_space_like_gymnasium() -> None:
    env = RecordingArmEnv()
    wrapped = SafeActionWrapper(env, [Sphere((5.0, 5.0), 0.1)])  # far away: filter inactive
    wrapped.reset(seed=0)
    wrapped.step(np.array([3.0, -7.0]))
    np.testing.assert_array_equal(env.received[0], [1.0, -1.0])


def test_unknown_point_lists_the_available_names() -> None:
    with pytest.raises(
        UnknownNameError, match=r"unknown point 'hand'.*sites: end_effector; bodies: link1"
    ):
        SafeActionWrapper(RecordingArmEnv(), [OBSTACLE], point="hand")


def test_non_box_and_non_mujoco_envs_are_refused() -> None:
    with pytest.raises(TypeError) as err:
        SafeActionWrapper(gym.make("CartPole-v1"), [OBSTACLE])
    assert str(err.value) == (
        "SafeActionWrapper needs a Box action space (continuous ctrl), got Discrete: Discrete(2)"
    )
    with pytest.raises(TypeError) as err:
        SafeActionWrapper(gym.make("Pendulum-v1"), [OBSTACLE])
    assert str(err.value).startswith(
        "SafeActionWrapper needs a MuJoCo env (env.unwrapped.model: mujoco.MjModel, "
        "env.unwrapped.data: mujoco.MjData), got PendulumEnv"
    )


def test_cost_flags_any_physics_step_inside_the_obstacle() -> None:
    # frame_skip 20: the tip dives in and may leave again within one env step
    base = TwoLinkArmEnv(frame_skip=20)
    wrapped = SafeActionWrapper(base, [OBSTACLE], discretization="continuous")
    wrapped.reset(seed=0, options={"scenario": "paper"})
    base.set_state(np.array([-np.pi / 2 + 0.1, 0.0]), np.array([-3.0, 0.0]))
    _, _, _, _, info = wrapped.step(np.zeros(2))
    assert info["cost"] == 1.0


def test_runs_inside_make_vec() -> None:
    envs = gym.make_vec(
        mjcbf.ENV_ID,
        num_envs=2,
        vectorization_mode="sync",
        wrappers=[lambda env: SafeActionWrapper(env, [OBSTACLE])],
    )
    envs.reset(seed=0)
    for _ in range(5):
        _, _, _, _, infos = envs.step(np.tile([0.0, -1.0], (2, 1)))
    assert "cbf" in infos and infos["cost"].shape == (2,)
    envs.close()


def test_reacher_v5_fingertip_stays_out_of_a_sphere() -> None:
    env = gym.make("Reacher-v5")
    # The fingertip starts 0.21 m from the base; keep it out of a 4 cm ball in its reach.
    wrapped = SafeActionWrapper(
        env, [Sphere((0.0, 0.15), 0.04), HalfSpace((0.0, 0.0, 1.0), -1.0)], point="fingertip"
    )
    wrapped.reset(seed=0)
    assert wrapped.cbf.period == pytest.approx(0.02)  # RK4 10 ms, frame_skip 2
    _, _, _, _, info = wrapped.step(np.zeros(2))
    assert info["cbf"]["feasible"] and np.isfinite(info["cbf"]["h"])


def test_runs_inside_async_make_vec() -> None:
    envs = gym.make_vec(
        mjcbf.ENV_ID,
        num_envs=2,
        vectorization_mode="async",
        wrappers=[lambda env: SafeActionWrapper(env, [OBSTACLE])],
    )
    try:
        envs.reset(seed=0)
        for _ in range(5):
            _, _, _, _, infos = envs.step(np.tile([0.0, -1.0], (2, 1)))
            assert infos["_cbf"].tolist() == [True, True]  # each sub-env filtered its own
            assert infos["cbf"]["feasible"].all() and infos["cost"].tolist() == [0.0, 0.0]
        assert infos["cost"].shape == (2,) and infos["cbf"]["active"].shape == (2,)
        envs.reset(seed=1)
    finally:
        envs.close()


def test_filtered_actions_stay_in_a_narrower_action_space() -> None:
    env = RecordingArmEnv()
    env.action_space = spaces.Box(-0.3, 0.3, (2,), dtype=np.float64)  # narrower than ctrlrange
    wrapped = SafeActionWrapper(env, [OBSTACLE])
    wrapped.reset(seed=0)
    for _ in range(50):
        wrapped.step(np.array([-0.3, -0.3]))
    assert all(np.all(np.abs(u) <= 0.3) for u in env.received)


def test_a_pickled_wrapper_steps_exactly_like_the_original() -> None:
    """Plain pickle (what spawn-based pools use) of a live wrapper: the copy computes with its
    own buffers (the Jacobian rows stay views after unpickling) and gives identical steps."""
    import pickle

    env = SafeActionWrapper(gym.make("mjcbf/TwoLinkArm-v0", frame_skip=5), Sphere((0.0, -2.0), 0.2))
    env.reset(seed=0, options={"scenario": "paper"})
    env.step(np.array([0.3, -0.2]))
    copy = pickle.loads(pickle.dumps(env))
    for _ in range(20):
        a = env.step(np.array([-1.0, 0.5]))
        b = copy.step(np.array([-1.0, 0.5]))
        np.testing.assert_array_equal(a[0], b[0])
        assert a[4]["cbf"]["h"] == b[4]["cbf"]["h"] and a[4]["cost"] == b[4]["cost"]
    assert copy.data is not env.data  # the wrapper's own reference to MjData


def test_the_cost_never_hides_a_violation_the_env_reports() -> None:
    """The filter guards the obstacle it was built with; an env that moves its own obstacle
    (``randomize_obstacle``) still reports the violations of the new one, and the wrapper's
    ``info["cost"]`` keeps them (the maximum of both; the env's own in ``env_cost``)."""
    env = gym.make("mjcbf/TwoLinkArm-v0", randomize_obstacle=True)
    wrapped = mjcbf.SafeActionWrapper(env, [OBSTACLE], discretization="continuous")
    wrapped.reset(seed=1)
    base = env.unwrapped
    assert not np.allclose(base.obstacle_center, OBSTACLE.center)  # type: ignore[attr-defined]
    q_in = None
    for elbow in np.linspace(-np.pi, np.pi, 73):  # a pose with the tip inside the env's obstacle
        for shoulder in np.linspace(-np.pi, np.pi, 73):
            base.set_state(np.array([shoulder, elbow]), np.zeros(2))  # type: ignore[attr-defined]
            if base.surface_distance() < -0.02:  # type: ignore[attr-defined]
                q_in = np.array([shoulder, elbow])
                break
        if q_in is not None:
            break
    assert q_in is not None
    base.set_state(q_in, np.zeros(2))  # type: ignore[attr-defined]
    _, _, _, _, info = wrapped.step(np.zeros(2))
    assert info["env_cost"] == 1.0 and info["cost"] == 1.0


ARGUMENTS: dict[str, Any] = {
    "obstacles": [OBSTACLE],
    "point": "end_effector",
    "time_headway": 1.0,
    "alpha": 2.0,
    "ctrl_bounds": "auto",
    "solver": "auto",
    "discretization": "sampled",
    "shield": "off",
    "robot": None,
    "self_collision": False,
    "joint_limits": False,
}


def _steps(env: Any, n: int = 10) -> list[tuple[np.ndarray, float]]:
    """Observations and filtered ctrl's first entry of ``n`` steps from the paper's start."""
    env.reset(seed=0, options={"scenario": "paper"})
    out = []
    for _ in range(n):
        obs, _, _, _, info = env.step(np.array([-1.0, 0.5]))
        out.append((obs, float(info["cbf"]["action"][0])))
    return out


def test_the_spec_records_the_arguments_and_gymnasium_make_rebuilds_the_wrapper() -> None:
    env = SafeActionWrapper(gym.make(mjcbf.ENV_ID, frame_skip=5), **ARGUMENTS)
    assert env._saved_kwargs == ARGUMENTS
    assert env.spec is not None and env.spec.kwargs == {"frame_skip": 5}
    (wrapper,) = env.spec.additional_wrappers
    assert wrapper.name == "SafeActionWrapper"
    assert wrapper.entry_point == "mjcbf.safety.wrapper:SafeActionWrapper"
    assert wrapper.kwargs == ARGUMENTS
    rebuilt = gym.make(env.spec)
    assert isinstance(rebuilt, SafeActionWrapper) and rebuilt.spec == env.spec
    assert rebuilt.unwrapped.frame_skip == 5  # type: ignore[attr-defined]
    assert rebuilt.cbf.tau_d == env.cbf.tau_d == ARGUMENTS["time_headway"]
    for (obs_a, u_a), (obs_b, u_b) in zip(_steps(env), _steps(rebuilt), strict=True):
        np.testing.assert_array_equal(obs_a, obs_b)
        assert u_a == u_b


def test_the_recorded_arguments_survive_pickle_and_deepcopy() -> None:
    import copy
    import pickle

    env = SafeActionWrapper(gym.make(mjcbf.ENV_ID, frame_skip=5), **ARGUMENTS)
    reference = _steps(env, 3)
    for clone in (pickle.loads(pickle.dumps(env)), copy.deepcopy(env)):
        assert clone._saved_kwargs == ARGUMENTS and clone.spec == env.spec
        for (obs_a, u_a), (obs_b, u_b) in zip(reference, _steps(clone, 3), strict=True):
            np.testing.assert_array_equal(obs_a, obs_b)
            assert u_a == u_b
        assert clone.data is not env.data


def test_the_whole_body_arguments_are_recorded_too() -> None:
    robot = [f"link{i}_geom" for i in range(1, 8)]
    env = SafeActionWrapper(
        gym.make(mjcbf.ARM7_ENV_ID), [mjcbf.Geom("obstacle")], robot=robot, shield="off"
    )
    assert env._saved_kwargs["robot"] == robot and env._saved_kwargs["obstacles"] == [
        mjcbf.Geom("obstacle")
    ]
    assert env.spec is not None
    rebuilt = gym.make(env.spec)
    assert isinstance(rebuilt, SafeActionWrapper) and rebuilt.spec == env.spec
    rebuilt.reset(seed=0)
    _, _, _, _, info = rebuilt.step(rebuilt.action_space.sample())
    assert "cbf" in info
