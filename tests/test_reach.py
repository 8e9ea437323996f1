"""mjcbf/TwoLinkArmReach-v0: registration, env checkers, the obstacle in the way, reward terms."""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import mjcbf
from mjcbf.envs.reach import EPISODE_STEPS, TwoLinkArmReachEnv, crossing_fraction
from mjcbf.errors import InvalidParameterError


def test_registered_with_a_2_5_s_episode_at_10_ms() -> None:
    spec = gym.spec(mjcbf.REACH_ENV_ID)
    assert spec.max_episode_steps == mjcbf.REACH_EPISODE_STEPS == EPISODE_STEPS == 250
    env = gym.make(mjcbf.REACH_ENV_ID)
    assert env.unwrapped.dt == pytest.approx(0.01)  # type: ignore[attr-defined]
    assert env.unwrapped.metadata["render_fps"] == 100
    np.testing.assert_array_equal(env.unwrapped.model.actuator_gear[:, 0], [40.0, 40.0])  # type: ignore[attr-defined]


IDS = [mjcbf.REACH_ENV_ID, mjcbf.REACH_V1_ENV_ID]


@pytest.mark.parametrize("env_id", IDS)
def test_gymnasium_check_env_is_silent(env_id: str, warnings_of: Callable[..., list[str]]) -> None:
    env = gym.make(env_id)
    assert warnings_of(check_env, env.unwrapped, skip_render_check=True) == []


@pytest.mark.parametrize("env_id", IDS)
@pytest.mark.parametrize("filtered", [False, True], ids=["raw", "SafeActionWrapper"])
def test_stable_baselines3_check_env_is_silent(
    env_id: str, filtered: bool, warnings_of: Callable[..., list[str]]
) -> None:
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    env: gym.Env[np.ndarray, np.ndarray] = gym.make(env_id)
    if filtered:
        env = mjcbf.SafeActionWrapper(env, env.unwrapped.obstacles)  # type: ignore[attr-defined]
    assert warnings_of(sb3_checker.check_env, env) == []


def test_the_obstacle_is_often_on_the_way() -> None:
    straight, arc = crossing_fraction(TwoLinkArmReachEnv(), resets=300)
    assert straight == pytest.approx(0.73, abs=0.06)  # 0.73 of 1000 resets (module docstring)
    assert arc > 0.95


def test_v1_draws_its_obstacle_at_every_reset_and_shows_it() -> None:
    env = gym.make(mjcbf.REACH_V1_ENV_ID).unwrapped
    assert env.obstacles == (mjcbf.Geom("obstacle_geom"),)  # type: ignore[attr-defined]
    drawn = []
    for seed in range(50):
        obs, _ = env.reset(seed=seed)
        c, r = env.obstacle_center, env.obstacle_radius  # type: ignore[attr-defined]
        np.testing.assert_array_equal(obs[12:], [*c, r])
        np.testing.assert_array_equal(env.data.mocap_pos[0, :2], c)  # type: ignore[attr-defined]
        geom = env.model.geom("obstacle_geom")  # type: ignore[attr-defined]
        assert geom.size[0] == r
        assert 0.9 <= np.linalg.norm(c) <= 1.6 and 0.1 <= r <= 0.25
        assert env.surface_distance() > 0.05  # type: ignore[attr-defined]
        drawn.append((*c, r))
    assert len(set(drawn)) == 50
    straight, _ = crossing_fraction(env, resets=300)  # type: ignore[arg-type]
    assert straight >= 0.5  # 0.645 of 1000 resets (module docstring)


def test_one_wrapper_follows_v1_obstacle_across_resets() -> None:
    """Built once, the filter guards each reset's obstacle: full-torque pushes at it from many
    resets never put the tip inside (V from the env's own count, every physics step)."""
    env = mjcbf.SafeActionWrapper(
        gym.make(mjcbf.REACH_V1_ENV_ID),
        (mjcbf.Geom("obstacle_geom"),),
        time_headway=0.2,
        alpha=10.0,
    )
    base = env.unwrapped
    violations = active = 0
    for seed in range(6):
        env.reset(seed=seed)
        for _ in range(120):
            mujoco_tip = base.end_effector()  # type: ignore[attr-defined]
            toward = base.obstacle_center - mujoco_tip  # type: ignore[attr-defined]
            q = base.data.qpos  # type: ignore[attr-defined]
            l1 = base.params.l1  # type: ignore[attr-defined]
            elbow = l1 * np.array([np.cos(q[0]), np.sin(q[0])])
            # the Jacobian transpose of the tip: torques that push the tip at the centre
            j1 = np.array([-mujoco_tip[1], mujoco_tip[0]])
            j2 = np.array([-(mujoco_tip - elbow)[1], (mujoco_tip - elbow)[0]])
            tau = np.array([j1 @ toward, j2 @ toward])
            action = np.clip(tau / max(np.max(np.abs(tau)), 1e-9), -1, 1).astype(np.float32)
            _, _, _, _, info = env.step(action)
            violations += info["violation_steps"]
            active += info["cbf"]["active"]
    assert violations == 0 and active > 0


def test_observation_and_reward() -> None:
    env = TwoLinkArmReachEnv(ctrl_cost_weight=0.5)
    obs, _ = env.reset(seed=3)
    p = env.end_effector()
    assert obs.dtype == np.float64 and obs.shape == (15,) and env.observation_space.contains(obs)
    np.testing.assert_allclose(obs[6:8], p)
    np.testing.assert_allclose(obs[8:10], env.goal)
    np.testing.assert_allclose(obs[10:12], env.goal - p)
    np.testing.assert_allclose(obs[12:], [1.3, 0.0, 0.2])
    np.testing.assert_allclose(obs[4:6], 0.0)  # starts at rest
    assert env.surface_distance() > 0.05 and np.linalg.norm(env.goal - env.obstacle_center) > 0.25
    obs, reward, terminated, truncated, info = env.step(np.array([0.2, -0.4], dtype=np.float32))
    distance = np.linalg.norm(env.end_effector() - env.goal)
    assert info["reward_distance"] == pytest.approx(-distance)
    assert info["reward_ctrl"] == pytest.approx(-0.5 * (0.2**2 + 0.4**2))
    assert reward == pytest.approx(info["reward_distance"] + info["reward_ctrl"])
    assert not terminated and not truncated and info["violation_steps"] == 0


def test_the_goal_pose_is_the_drawn_reference_and_reaches_the_goal() -> None:
    env = TwoLinkArmReachEnv()
    env.reset(seed=5)
    env.set_state(env.reference, np.zeros(2))  # the inverse kinematics of the goal
    np.testing.assert_allclose(env.end_effector(), env.goal, atol=1e-12)
    _, reward, *_ = env.step(np.zeros(2, dtype=np.float32))
    assert reward == pytest.approx(0.0, abs=1e-9)


def test_resets_are_deterministic_and_vary() -> None:
    a, b, c = TwoLinkArmReachEnv(), TwoLinkArmReachEnv(), TwoLinkArmReachEnv()
    obs_a, _ = a.reset(seed=11)
    obs_b, _ = b.reset(seed=11)
    obs_c, _ = c.reset(seed=12)
    np.testing.assert_array_equal(obs_a, obs_b)
    assert not np.allclose(obs_a[:12], obs_c[:12], atol=1e-3)


def test_bad_arguments_say_what_is_valid() -> None:
    with pytest.raises(InvalidParameterError) as err:
        TwoLinkArmReachEnv(obstacle_center=(1.9, 0.0))
    assert str(err.value) == (
        "obstacle centre at 1.9 m from the shoulder with radius 0.2 m leaves no room for the "
        "start and the goal: the centre's distance must lie in (0.2, 1.8) m and the radius "
        "below 0.602 m"
    )
    with pytest.raises(InvalidParameterError, match=r"radius 0\.4 m leaves no room.*0\.396 m"):
        TwoLinkArmReachEnv(obstacle_radius=0.4)
