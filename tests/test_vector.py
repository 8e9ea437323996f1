"""Vector envs: VectorSafeActionWrapper, SafeActionWrapper per sub-env, autoreset, pickling."""

from __future__ import annotations

import functools
import pickle
from typing import Any

import cloudpickle
import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import mjcbf
from mjcbf import SafeActionWrapper, VectorSafeActionWrapper
from mjcbf.errors import InvalidActionError

N_ENVS = 3
EPISODE = 6  # control steps per episode: short, so that every run below autoresets
OBSTACLES = gym.make(mjcbf.REACH_ENV_ID).unwrapped.obstacles  # type: ignore[attr-defined]
SAFE = functools.partial(SafeActionWrapper, obstacles=OBSTACLES)


def _nominal(steps: int) -> np.ndarray:
    """Full-torque actions of random sign: often cut by the filter. Shape (steps, N_ENVS, 2)."""
    return np.random.default_rng(7).choice([-1.0, 1.0], size=(steps, N_ENVS, 2))


def _single_env_runs(
    mode: AutoresetMode, actions: np.ndarray
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The oracle: one SafeActionWrapper per env, stepped and reset by hand as ``mode`` says.
    Returns the observations and the applied ctrl (one row per env) after each step."""
    envs = [SAFE(gym.make(mjcbf.REACH_ENV_ID, max_episode_steps=EPISODE)) for _ in range(N_ENVS)]
    for i, env in enumerate(envs):
        env.reset(seed=i)
    ended = np.zeros(N_ENVS, dtype=bool)
    obs_log, ctrl_log = [], []
    for batch in actions:
        obs = []
        for i, env in enumerate(envs):
            if mode == AutoresetMode.NEXT_STEP and ended[i]:
                o, _ = env.reset()
                ended[i] = False
            else:
                o, _, terminated, truncated, _ = env.step(batch[i])
                ended[i] = terminated or truncated
                if ended[i] and mode != AutoresetMode.NEXT_STEP:
                    o, _ = env.reset()  # same_step; disabled: the caller resets at once
            obs.append(o)
        obs_log.append(np.array(obs))
        ctrl_log.append(np.array([env.unwrapped.data.ctrl.copy() for env in envs]))  # type: ignore[attr-defined]
    return obs_log, ctrl_log


def _vector(mode: AutoresetMode, per_sub_env: bool) -> Any:
    wrappers = [SAFE] if per_sub_env else None
    vec = gym.make_vec(
        mjcbf.REACH_ENV_ID,
        N_ENVS,
        vectorization_mode="sync",
        vector_kwargs={"autoreset_mode": mode},
        wrappers=wrappers,
        max_episode_steps=EPISODE,
    )
    return vec if per_sub_env else VectorSafeActionWrapper(vec, OBSTACLES)


@pytest.mark.parametrize("per_sub_env", [False, True], ids=["batch", "per-sub-env"])
@pytest.mark.parametrize("mode", list(AutoresetMode), ids=lambda m: m.value)
def test_vector_filtering_equals_single_env_filtering(
    mode: AutoresetMode, per_sub_env: bool
) -> None:
    actions = _nominal(3 * EPISODE)
    expected_obs, expected_ctrl = _single_env_runs(mode, actions)
    vec = _vector(mode, per_sub_env)
    vec.reset(seed=0)
    active = 0
    for k, batch in enumerate(actions):
        obs, _, terminated, truncated, info = vec.step(batch)
        ended = terminated | truncated
        if mode == AutoresetMode.DISABLED and ended.any():
            obs, _ = vec.reset(options={"reset_mask": ended})
        np.testing.assert_array_equal(obs, expected_obs[k])
        ctrl = np.array([sub.unwrapped.data.ctrl for sub in vec.unwrapped.envs])
        np.testing.assert_array_equal(ctrl, expected_ctrl[k])
        if "cbf" in info:
            active += int(np.count_nonzero(info["cbf"]["active"] & info["cbf"]["_active"]))
    assert active > 5  # the filter did change actions: the comparison is not of nominal ones
    vec.close()


def test_next_step_autoreset_reports_no_filtering_for_the_reset_sub_envs() -> None:
    vec = _vector(AutoresetMode.NEXT_STEP, per_sub_env=False)
    vec.reset(seed=0)
    for batch in _nominal(EPISODE):
        _, _, _, truncated, info = vec.step(batch)
    assert truncated.all() and info["_cbf"].all()
    _, reward, _, _, info = vec.step(_nominal(1)[0])  # every sub-env is reset on this step
    assert "cbf" not in info and "_cbf" not in info  # nothing was filtered
    np.testing.assert_array_equal(reward, 0.0)
    np.testing.assert_array_equal(info["cost"], 0.0)  # the reset starts outside the obstacle
    assert info["_cost"].all()  # the env's own reset info says so
    _, _, _, _, info = vec.step(_nominal(1)[0])
    assert info["_cbf"].all() and info["cbf"]["nominal_action"].shape == (N_ENVS, 2)
    assert info["cbf"]["V"].dtype == np.float64 and info["cost"].shape == (N_ENVS,)


def test_batched_info_has_the_single_env_keys_and_masks() -> None:
    vec = _vector(AutoresetMode.NEXT_STEP, per_sub_env=False)
    vec.reset(seed=0)
    _, _, _, _, info = vec.step(_nominal(1)[0])
    single = SAFE(gym.make(mjcbf.REACH_ENV_ID))
    single.reset(seed=0)
    _, _, _, _, single_info = single.step(_nominal(1)[0][0])
    assert set(info["cbf"]) == set(single_info["cbf"]) | {f"_{k}" for k in single_info["cbf"]}
    assert info["cbf"]["V"][0] == single_info["cbf"]["V"]
    assert info["cost"][0] == single_info["cost"]


def test_refuses_async_vector_envs_and_names_the_alternative() -> None:
    vec = gym.make_vec(mjcbf.REACH_ENV_ID, 2, vectorization_mode="async")
    try:
        with pytest.raises(TypeError) as err:
            VectorSafeActionWrapper(vec, OBSTACLES)
    finally:
        vec.close()
    assert str(err.value) == (
        "VectorSafeActionWrapper needs a SyncVectorEnv (it filters in this process, reading "
        "each sub-env's MjData), got AsyncVectorEnv; for async or subprocess vector envs filter "
        'inside each sub-env instead: gym.make_vec(id, n, vectorization_mode="async", '
        "wrappers=[functools.partial(mjcbf.SafeActionWrapper, obstacles=...)])"
    )


@pytest.mark.parametrize(
    ("actions", "message"),
    [
        (np.zeros((2, 2)), "actions must have shape (3, 2), got shape (2, 2)"),
        ("left", "actions must be numeric, got 'left'"),
        (
            np.array([[0.0, 0.0], [np.nan, 0.0], [0.0, 0.0]]),
            "action must be finite (no NaN or inf), got [nan, 0.0]",
        ),
    ],
)
def test_bad_batches_are_refused_before_anything_is_simulated(actions: Any, message: str) -> None:
    vec = _vector(AutoresetMode.NEXT_STEP, per_sub_env=False)
    vec.reset(seed=0)
    before = [sub.unwrapped.data.time for sub in vec.unwrapped.envs]
    with pytest.raises(InvalidActionError) as err:
        vec.step(actions)
    assert str(err.value) == message
    assert [sub.unwrapped.data.time for sub in vec.unwrapped.envs] == before


def test_the_per_sub_env_factory_pickles_and_runs_in_async_vector_envs() -> None:
    factory = pickle.loads(pickle.dumps(SAFE))  # plain pickle: what spawn-based pools use
    assert factory.keywords["obstacles"] == OBSTACLES
    vec = gym.make_vec(mjcbf.REACH_ENV_ID, 2, vectorization_mode="async", wrappers=[factory])
    try:
        vec.reset(seed=0)
        for _ in range(3):
            _, _, _, _, info = vec.step(np.tile([1.0, 1.0], (2, 1)))
        assert info["_cbf"].all() and info["cbf"]["feasible"].all()
        assert info["cost"].shape == (2,)
        vec.reset(seed=1)
    finally:
        vec.close()


def test_the_wrapper_runs_in_stable_baselines3_subprocess_envs() -> None:
    vec_env = pytest.importorskip("stable_baselines3.common.vec_env")
    # forkserver (SB3's default here): each env fn crosses to its process pickled
    venv = vec_env.SubprocVecEnv([lambda: SAFE(gym.make(mjcbf.REACH_ENV_ID))] * 2)
    try:
        venv.seed(0)
        venv.reset()
        for _ in range(10):
            _, _, _, infos = venv.step(np.ones((2, 2), dtype=np.float32))
        assert [info["cost"] for info in infos] == [0.0, 0.0]
        assert all(info["cbf"]["feasible"] for info in infos)
    finally:
        venv.close()


def test_a_live_vector_wrapper_pickles_and_steps_like_the_original() -> None:
    vec = _vector(AutoresetMode.NEXT_STEP, per_sub_env=False)
    vec.reset(seed=0)
    copy = pickle.loads(cloudpickle.dumps(vec))  # make_vec keeps its env factories: closures
    for batch in _nominal(30):
        a, b = vec.step(batch), copy.step(batch)
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[4]["cost"], b[4]["cost"])


def test_same_step_autoreset_keeps_the_env_cost_of_the_final_step() -> None:
    """Under same-step autoreset an ended sub-env's info is its reset's; its own cost of the step
    that ended it is in ``final_info``, and ``info["cost"]``/``["env_cost"]`` keep it."""
    vec = gym.make_vec(
        mjcbf.REACH_ENV_ID,
        2,
        vectorization_mode="sync",
        vector_kwargs={"autoreset_mode": AutoresetMode.SAME_STEP},
    )
    envs = mjcbf.VectorSafeActionWrapper(
        vec, [mjcbf.Sphere((0.0, 2.0), 0.2)], discretization="continuous"
    )
    envs.reset(seed=0)
    base = vec.unwrapped.envs[0].unwrapped  # type: ignore[attr-defined]
    grid = np.linspace(-np.pi, np.pi, 73)
    inside = next(
        np.array([a, b])
        for a in grid
        for b in grid
        if (base.set_state(np.array([a, b]), np.zeros(2)) or True)
        and base.surface_distance() < -0.05
    )
    while True:
        for sub in vec.unwrapped.envs:  # type: ignore[attr-defined]
            sub.unwrapped.set_state(inside, np.zeros(2))  # keep both inside the env's obstacle
        _, _, terminated, truncated, info = envs.step(np.zeros((2, 2)))
        if np.any(terminated | truncated):
            break
    assert np.all(info["final_info"]["cost"] == 1.0)
    np.testing.assert_array_equal(info["env_cost"], [1.0, 1.0])
    np.testing.assert_array_equal(info["cost"], [1.0, 1.0])


def test_the_vector_wrapper_records_its_arguments_and_copies_keep_them() -> None:
    import copy

    arguments = {"obstacles": OBSTACLES, "time_headway": 0.5, "shield": "off"}
    vec = VectorSafeActionWrapper(
        gym.make_vec(mjcbf.REACH_ENV_ID, N_ENVS, vectorization_mode="sync"), **arguments
    )
    assert vec._saved_kwargs == arguments
    vec.reset(seed=0)
    for clone in (pickle.loads(cloudpickle.dumps(vec)), copy.deepcopy(vec)):
        assert clone._saved_kwargs == arguments
        assert clone.wrappers[0].data is not vec.wrappers[0].data
        for batch in _nominal(3):
            np.testing.assert_array_equal(clone.step(batch)[0], vec.step(batch)[0])
        vec.reset(seed=0)
