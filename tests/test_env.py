"""TwoLinkArm-v0: the Gymnasium contract, determinism, scenarios, the problem the filter solves."""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import mjcbf
from mjcbf.envs import TwoLinkArmEnv, analytic, get_scenario
from mjcbf.errors import InvalidParameterError, UnknownNameError
from mjcbf.safety import PDController


def test_registered_with_max_episode_steps() -> None:
    spec = gym.spec(mjcbf.ENV_ID)
    assert spec.max_episode_steps == mjcbf.MAX_EPISODE_STEPS == 60_000


def test_check_env_passes_without_any_warning(warnings_of: Callable[..., list[str]]) -> None:
    env = gym.make(mjcbf.ENV_ID)
    assert warnings_of(check_env, env.unwrapped, skip_render_check=True) == []


def _rollout(seed: int, steps: int = 200) -> list[np.ndarray]:
    env = gym.make(mjcbf.ENV_ID, randomize_obstacle=True)
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    out = [obs]
    for _ in range(steps):
        obs, reward, *_ = env.step(env.action_space.sample())
        out.append(np.append(obs, float(reward)))
    return out


def test_same_seed_gives_exactly_the_same_rollout() -> None:
    a, b = _rollout(7), _rollout(7)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    c = _rollout(8)
    assert not np.array_equal(a[0], c[0])


def test_observations_lie_in_the_space_and_hold_no_constant_entry() -> None:
    env = TwoLinkArmEnv(randomize_obstacle=True)
    firsts = []
    for seed in range(5):
        obs, _ = env.reset(seed=seed)
        firsts.append(obs)
        assert env.observation_space.contains(obs) and obs.dtype == np.float64
        for _ in range(20):
            obs, *_ = env.step(env.action_space.sample())
            assert env.observation_space.contains(obs)
    assert np.all(np.ptp(np.array(firsts), axis=0) > 0.0)


def test_observation_layout() -> None:
    env = TwoLinkArmEnv()
    obs, _ = env.reset(seed=0, options={"scenario": "paper"})
    sc = get_scenario("paper")
    q = np.array(sc.q0)
    np.testing.assert_allclose(obs[0:2], np.cos(q))
    np.testing.assert_allclose(obs[2:4], np.sin(q))
    np.testing.assert_allclose(obs[4:6], 0.0)
    np.testing.assert_allclose(obs[6:8], sc.reference)
    np.testing.assert_allclose(obs[8:10], analytic.forward_kinematics(q, 1.0, 1.0))
    np.testing.assert_allclose(obs[10:13], [0.0, -2.0, 0.2])


def test_paper_scenario_reset_is_exact_and_vertical_adds_gravity() -> None:
    env = TwoLinkArmEnv()
    env.reset(seed=3, options={"scenario": "paper"})
    np.testing.assert_array_equal(env.data.qpos, [-np.pi / 2 - 0.25, -np.pi / 8])
    np.testing.assert_array_equal(env.data.qvel, [0.0, 0.0])
    np.testing.assert_array_equal(env.model.opt.gravity, [0.0, 0.0, 0.0])
    env.reset(seed=3, options={"scenario": "paper-vertical"})
    np.testing.assert_array_equal(env.model.opt.gravity, [0.0, -9.81, 0.0])
    env.reset(seed=3)  # a plain reset restores the env's own gravity
    np.testing.assert_array_equal(env.model.opt.gravity, [0.0, 0.0, 0.0])


def test_plain_reset_starts_outside_the_obstacle() -> None:
    env = TwoLinkArmEnv(randomize_obstacle=True)
    for seed in range(50):
        _, info = env.reset(seed=seed)
        assert info["V"] >= 0.05 and info["cost"] == 0.0


def test_unknown_scenario_lists_the_valid_names() -> None:
    env = TwoLinkArmEnv()
    with pytest.raises(UnknownNameError) as err:
        env.reset(options={"scenario": "paper-upside-down"})
    assert str(err.value) == (
        "unknown scenario 'paper-upside-down'; valid scenarios: paper, paper-vertical"
    )


def test_bad_env_arguments_raise() -> None:
    with pytest.raises(InvalidParameterError, match=r"obstacle_radius must be a finite number > 0"):
        TwoLinkArmEnv(obstacle_radius=-0.1)
    with pytest.raises(InvalidParameterError, match=r"frame_skip must be an integer >= 1, got 0"):
        TwoLinkArmEnv(frame_skip=0)


def test_reward_and_info_terms() -> None:
    env = TwoLinkArmEnv(ctrl_cost_weight=0.5)
    env.reset(seed=0, options={"scenario": "paper"})
    _, reward, terminated, truncated, info = env.step(np.array([0.2, -0.4]))
    assert reward == pytest.approx(info["reward_tracking"] + info["reward_ctrl"])
    assert info["reward_ctrl"] == pytest.approx(-0.5 * (0.2**2 + 0.4**2))
    assert info["reward_tracking"] < 0.0 and not terminated and not truncated
    assert set(info) == {"reward_tracking", "reward_ctrl", "V", "cost", "violation_steps"}


def test_cost_is_set_by_any_physics_step_inside_the_obstacle() -> None:
    # Start on the obstacle's rim moving inward fast: with frame_skip 20 the tip dives in and,
    # pushed back by full torque, may leave again within the step; cost must still be 1.
    env = TwoLinkArmEnv(frame_skip=20)
    env.reset(seed=0, options={"scenario": "paper"})
    q = np.array([-np.pi / 2 + 0.1, 0.0])
    env.set_state(q, np.array([-1.0, 0.0]))
    _, _, _, _, info = env.step(np.zeros(2))
    assert info["cost"] == 1.0
    assert 1 <= info["violation_steps"] <= 20


def test_unfiltered_paper_scenario_enters_the_obstacle() -> None:
    env = TwoLinkArmEnv()
    env.reset(seed=0, options={"scenario": "paper"})
    sc = get_scenario("paper")
    pd = PDController(env.model, sc.reference, kp=sc.kp, kd=sc.kd)
    min_V = np.inf
    for _ in range(20_000):  # 20 s
        mujoco.mj_forward(env.model, env.data)
        _, _, _, _, info = env.step(pd(env.data))
        min_V = min(min_V, info["V"])
    assert min_V < -0.1  # deep inside the 0.2 m obstacle: the problem the filter solves


def test_rgb_array_render_is_not_black() -> None:
    env = TwoLinkArmEnv(render_mode="rgb_array", width=320, height=240)
    env.reset(seed=0, options={"scenario": "paper"})
    try:
        frame = env.render()
    except Exception as err:  # pragma: no cover - only where no GL backend can start
        pytest.skip(f"no headless GL backend: {err}")
    finally:
        pass
    assert frame is not None and frame.shape == (240, 320, 3)
    assert frame.mean() > 20
    env.close()
