"""Arm7 (7-DoF arm with position servos and a box): the model, the Gymnasium contract, resets,
the servos holding against gravity, and an unfiltered arm that can be driven into the box."""

from __future__ import annotations

from collections.abc import Callable
from importlib import resources
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env
from gymnasium.wrappers import TimeLimit

import mjcbf
from mjcbf.envs.arm7 import EPISODE_STEPS, Arm7Env
from mjcbf.errors import InvalidParameterError, UnknownNameError

# The one warning check_env gives: the action is the servos' position targets in radians (the
# joint ranges), as the safety wrapper needs (action = ctrl), not a normalized [-1, 1] box.
_NORMALIZED_ACTION_HINT = "we recommend using a symmetric and normalized space"


def _load_model() -> mujoco.MjModel:
    asset = resources.files("mjcbf.assets").joinpath("arm7.xml")
    return mujoco.MjModel.from_xml_path(str(asset))


def _min_box_distance(env: Arm7Env) -> float:
    """The links-to-box distance recomputed on a fresh MjData from the env's qpos and box pose."""
    model = env.model
    data = mujoco.MjData(model)
    data.qpos[:] = env.data.qpos
    data.mocap_pos[:] = env.data.mocap_pos
    data.mocap_quat[:] = env.data.mocap_quat
    mujoco.mj_kinematics(model, data)
    box = model.geom("obstacle").id
    return min(
        mujoco.mj_geomDistance(model, data, model.geom(f"link{i}_geom").id, box, 10.0, None)
        for i in range(1, 8)
    )


def test_model_compiles_with_seven_position_servos_with_force_limits() -> None:
    model = _load_model()
    assert model.nu == model.nv == model.njnt == 7
    assert model.opt.timestep == 0.002 and model.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    for i in range(model.nu):
        assert model.actuator(i).name == f"actuator{i + 1}"
        assert model.actuator_trnid[i, 0] == model.joint(f"joint{i + 1}").id
        # a position servo: force = kp ctrl - kp q - kv q̇
        kp = model.actuator_gainprm[i, 0]
        assert kp > 0 and model.actuator_biasprm[i, 1] == -kp and model.actuator_biasprm[i, 2] < 0
        assert model.actuator_forcelimited[i] and model.actuator_forcerange[i, 1] > 0
        np.testing.assert_array_equal(model.actuator_ctrlrange[i], model.jnt_range[i])
        assert model.jnt_limited[i]
    assert all(model.geom(g).contype == 0 for g in ("obstacle", "floor"))
    assert model.body("obstacle_body").mocapid[0] >= 0
    # the servos' explicit velocity feedback is well inside Euler's stability limit
    kv = -model.actuator_biasprm[:, 2]
    assert np.all(kv * model.opt.timestep / model.dof_armature < 0.5)


def test_check_env_gives_only_the_normalized_action_hint(
    warnings_of: Callable[..., list[str]],
) -> None:
    env = Arm7Env()
    caught = warnings_of(check_env, env.unwrapped, skip_render_check=True)
    assert all(_NORMALIZED_ACTION_HINT in message for message in caught), caught
    assert env.metadata["render_fps"] == 50 and env.dt == pytest.approx(0.02)
    assert isinstance(env.action_space, spaces.Box) and env.action_space.dtype == np.float32
    low, high = env.model.actuator_ctrlrange.T  # float32 bounds, rounded into the ctrlrange
    assert np.all(env.action_space.low >= low) and np.all(env.action_space.high <= high)
    np.testing.assert_allclose(env.action_space.low, low, atol=1e-6)
    np.testing.assert_allclose(env.action_space.high, high, atol=1e-6)


def _rollout(seed: int) -> list[np.ndarray]:
    env = TimeLimit(Arm7Env(), EPISODE_STEPS)
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    out = [obs]
    for _ in range(EPISODE_STEPS):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        out.append(np.append(obs, [float(reward), info["V"], info["cost"]]))
        if terminated or truncated:
            break
    assert truncated and len(out) == EPISODE_STEPS + 1
    return out


def test_same_seed_gives_exactly_the_same_rollout() -> None:
    a, b = _rollout(3), _rollout(3)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not np.array_equal(a[0], _rollout(4)[0])


def test_observation_layout_and_reward_terms() -> None:
    env = Arm7Env()
    obs, info = env.reset(seed=0)
    assert obs.shape == (28,) and obs.dtype == np.float64
    assert env.observation_space.contains(obs)
    np.testing.assert_array_equal(obs[:7], env.data.qpos)
    np.testing.assert_array_equal(obs[7:14], env.data.qvel)
    np.testing.assert_allclose(obs[14:17], env.data.site("end_effector").xpos)
    np.testing.assert_array_equal(obs[17:20], env.goal)
    np.testing.assert_array_equal(obs[20:23], env.data.body("obstacle_body").xpos)
    np.testing.assert_allclose(obs[23:25], [np.cos(env.obstacle_yaw), np.sin(env.obstacle_yaw)])
    np.testing.assert_array_equal(obs[25:28], [0.08, 0.08, 0.15])
    np.testing.assert_array_equal(env.data.ctrl, env.data.qpos)  # the servos hold the start
    assert info["cost"] == 0.0 and info["V"] == pytest.approx(env.surface_distance())
    assert env.robot_geoms == tuple(f"link{i}_geom" for i in range(1, 8))
    assert env.obstacle_geom == "obstacle"
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert not terminated and not truncated
    assert reward == pytest.approx(info["reward_distance"] + info["reward_ctrl"])
    assert info["reward_distance"] == pytest.approx(-np.linalg.norm(obs[14:17] - obs[17:20]))
    assert info["violation_steps"] == 0 and set(info) >= {"V", "cost"}


def test_resets_move_the_box_and_start_clear_of_it() -> None:
    env = Arm7Env()
    centres, yaws = [], []
    for seed in range(20):
        obs, info = env.reset(seed=seed)
        centres.append(obs[20:23])
        yaws.append(env.obstacle_yaw)
        radius = np.hypot(*obs[20:22])
        assert 0.35 <= radius <= 0.65 and obs[20] >= 0.0 and 0.15 <= obs[22] <= 0.8
        assert _min_box_distance(env) >= 0.05
        assert info["V"] == pytest.approx(_min_box_distance(env))
        assert obs[16] > 0.05  # the end effector starts above the floor
        assert np.all(np.abs(obs[7:14]) <= 0.1)
        low, high = env.model.jnt_range.T
        mid, half = (low + high) / 2, (high - low) / 2
        assert np.all(np.abs(obs[:7] - mid) <= 0.7 * half)
    assert len({tuple(c) for c in centres}) == 20 and len(set(yaws)) == 20
    # successive resets without a new seed also move it
    env.reset(seed=0)
    first = env.obstacle_center
    env.reset()
    assert not np.array_equal(first, env.obstacle_center)


def test_options_override_the_box_the_state_and_the_goal() -> None:
    env = Arm7Env()
    q = np.array([0.3, -0.4, 0.2, -1.6, 0.1, 0.5, -0.2])
    options: dict[str, Any] = {
        "obstacle_pos": (0.45, -0.2, 0.3),
        "obstacle_yaw": 0.7,
        "qpos": q,
        "qvel": np.full(7, 0.05),
        "goal": [0.4, 0.3, 0.5],
    }
    obs, _ = env.reset(seed=1, options=options)
    np.testing.assert_array_equal(obs[20:23], [0.45, -0.2, 0.3])
    mocap = env.model.body("obstacle_body").mocapid[0]
    np.testing.assert_allclose(env.data.mocap_quat[mocap], [np.cos(0.35), 0, 0, np.sin(0.35)])
    np.testing.assert_allclose(obs[23:25], [np.cos(0.7), np.sin(0.7)])
    np.testing.assert_array_equal(obs[:7], q)
    np.testing.assert_array_equal(obs[7:14], 0.05)
    np.testing.assert_array_equal(obs[17:20], [0.4, 0.3, 0.5])
    np.testing.assert_array_equal(env.data.ctrl, q)
    # the box alone: the sampler keeps the start clear of that box
    obs, _ = env.reset(seed=2, options={"obstacle_pos": (0.5, 0.0, 0.4), "obstacle_yaw": 0})
    np.testing.assert_array_equal(obs[20:23], [0.5, 0.0, 0.4])
    assert _min_box_distance(env) >= 0.05


@pytest.mark.parametrize(
    "options",
    [
        {"obstacle_pos": (0.5, 0.0)},
        {"obstacle_pos": (0.5, np.nan, 0.3)},
        {"obstacle_pos": (50.0, 0.0, 0.3)},
        {"obstacle_pos": "here"},
        {"obstacle_yaw": np.inf},
        {"obstacle_yaw": (0.1, 0.2)},
        {"qpos": np.zeros(6)},
        {"qpos": np.zeros(7)},  # joint4 must lie in [-3.0, -0.1]
        {"qvel": np.full(7, np.inf)},
        {"goal": [[0.1, 0.2, 0.3]]},
        {"obstacle_pos": (0.0, 0.0, 0.4)},  # the box on the arm: no clear start exists
    ],
)
def test_bad_options_raise(options: dict[str, Any]) -> None:
    with pytest.raises(InvalidParameterError):
        Arm7Env().reset(seed=0, options=options)


def test_unknown_option_and_bad_arguments_raise() -> None:
    with pytest.raises(UnknownNameError, match="obstacle_pos"):
        Arm7Env().reset(seed=0, options={"obstacle_position": (0.5, 0.0, 0.4)})
    for kwargs in ({"frame_skip": 0}, {"ctrl_cost_weight": -1.0}, {"reset_fraction": 1.5}):
        with pytest.raises(InvalidParameterError):
            Arm7Env(**kwargs)


def test_servos_hold_the_start_pose_against_gravity() -> None:
    env = Arm7Env()
    for seed in range(6):
        obs, _ = env.reset(seed=seed)
        q0 = obs[:7].copy()
        deviation = 0.0
        for _ in range(EPISODE_STEPS):
            obs, *_ = env.step(q0.astype(np.float32))
            deviation = max(deviation, float(np.max(np.abs(obs[:7] - q0))))
        assert deviation < 0.1, (seed, deviation)


def test_random_targets_keep_the_simulation_finite() -> None:
    env = Arm7Env()
    for seed in range(3):
        env.reset(seed=seed)
        env.action_space.seed(seed)
        for _ in range(EPISODE_STEPS):
            obs, reward, *_ = env.step(env.action_space.sample())
            assert np.all(np.isfinite(obs)) and np.isfinite(reward)
            assert env.observation_space.contains(obs)


def test_targets_inside_the_box_drive_the_unfiltered_arm_into_it() -> None:
    env = Arm7Env()
    entered = []
    for seed in range(5):
        env.reset(seed=seed)
        target = env.reaching_pose(env.obstacle_center)
        np.testing.assert_array_equal(env.data.ctrl, env.data.qpos)  # reaching_pose: no side effect
        steps = 0
        for _ in range(EPISODE_STEPS):
            *_, info = env.step(target.astype(np.float32))
            steps += info["violation_steps"]
            assert info["cost"] == float(info["violation_steps"] > 0)
        entered.append(steps > 0)
    assert sum(entered) >= 3, entered


@pytest.mark.parametrize("filtered", [False, True], ids=["raw", "SafeActionWrapper"])
def test_arm7_reach_passes_both_env_checkers_silently(
    filtered: bool, warnings_of: Callable[..., list[str]]
) -> None:
    """mjcbf/Arm7Reach-v0: ctrl in [-1, 1]^7, so neither Gymnasium's nor SB3's check_env warns."""
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    env: gym.Env[np.ndarray, np.ndarray] = gym.make(mjcbf.ARM7_REACH_ENV_ID)
    assert warnings_of(check_env, env.unwrapped, skip_render_check=True) == []
    space = env.action_space
    assert isinstance(space, spaces.Box) and space.dtype == np.float32
    np.testing.assert_array_equal(space.low, -1.0)
    np.testing.assert_array_equal(space.high, 1.0)
    if filtered:
        base = env.unwrapped
        env = mjcbf.SafeActionWrapper(
            env,
            (mjcbf.Geom(base.obstacle_geom),),  # type: ignore[attr-defined]
            robot=list(base.robot_geoms),  # type: ignore[attr-defined]
        )
    assert warnings_of(sb3_checker.check_env, env) == []


def test_arm7_reach_servos_track_the_rescaled_target_with_the_same_force() -> None:
    """The normalized servo's force kp·s·ctrl + kp·c − kp q − kv q̇ equals the plain servo's at the
    target q* = c + s·ctrl, so both envs step identically from the same reset."""
    plain, reach = Arm7Env(), gym.make(mjcbf.ARM7_REACH_ENV_ID).unwrapped
    plain.reset(seed=4)
    reach.reset(seed=4)
    np.testing.assert_array_equal(plain.data.qpos, reach.data.qpos)  # type: ignore[attr-defined]
    np.testing.assert_allclose(
        reach.servo_target(reach.data.ctrl),  # type: ignore[attr-defined]
        reach.data.qpos,  # type: ignore[attr-defined]
        atol=1e-12,
    )  # the servos hold the start
    rng = np.random.default_rng(0)
    low, high = plain.model.actuator_ctrlrange.T
    for _ in range(20):
        ctrl = rng.uniform(-1.0, 1.0, size=7)
        target = reach.servo_target(ctrl)  # type: ignore[attr-defined]
        assert np.all(target >= low - 1e-12) and np.all(target <= high + 1e-12)
        _, r_plain, *_ = plain.step(target.astype(np.float64))
        _, r_reach, *_ = reach.step(ctrl)
        np.testing.assert_allclose(reach.data.qpos, plain.data.qpos, atol=1e-9)  # type: ignore[attr-defined]
        assert r_reach == pytest.approx(r_plain, abs=1e-9)


@pytest.mark.parametrize("kind", ["adversarial", "towards"])
def test_the_pushing_policies_drive_arm7_reach_into_the_box_as_arm7(kind: str) -> None:
    """The policies map servo targets to ctrl through each actuator's gain and bias
    (``servo_ctrl``), so on Arm7Reach-v0 (ctrl in [-1, 1]) they push exactly as on Arm7-v0."""
    from mjcbf.policies import adversarial_policy, towards_obstacle
    from mjcbf.safety.geometry import Subtree, resolve_robot

    counts = []
    for env_id in (mjcbf.ARM7_ENV_ID, mjcbf.ARM7_REACH_ENV_ID):
        env: Any = gym.make(env_id).unwrapped
        obstacle = env.model.geom("obstacle").id
        robot = resolve_robot(env.model, Subtree("link1"))
        make = adversarial_policy if kind == "adversarial" else towards_obstacle
        violations = 0
        for seed in range(3):
            env.reset(seed=seed)
            policy = make(env, obstacle, robot, None)
            for k in range(100):
                mujoco.mj_forward(env.model, env.data)
                *_, info = env.step(np.asarray(policy(k, env.data), dtype=np.float32))
                violations += info["violation_steps"]
        counts.append(violations)
    assert counts[0] > 0 and counts[0] == counts[1]
