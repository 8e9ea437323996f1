"""PPO-Lagrangian's parts: the multiplier's projected dual ascent, the penalised reward, the
update at the end of each rollout."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from stable_baselines3.common.vec_env import DummyVecEnv

from mjcbf.bench.lagrangian import LagrangeMultiplier, LagrangianReward
from mjcbf.errors import InvalidParameterError


def test_dual_ascent_steps_on_the_mean_episode_cost_and_stays_nonnegative() -> None:
    lam = LagrangeMultiplier(cost_limit=2.0, learning_rate=0.5)
    assert lam.update([4.0, 6.0]) == pytest.approx(0.5 * (5.0 - 2.0))  # 1.5
    assert lam.update([]) == pytest.approx(1.5)  # no episode ended: no step
    assert lam.update([0.0]) == pytest.approx(0.5)  # 1.5 + 0.5 (0 - 2)
    assert lam.update([0.0, 0.0]) == 0.0  # projected onto λ ≥ 0, not -0.5
    assert lam.history == pytest.approx([0.0, 1.5, 1.5, 0.5, 0.0])


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"cost_limit": -1.0, "learning_rate": 0.1}, "cost_limit"),
        ({"cost_limit": 1.0, "learning_rate": 0.0}, "learning_rate"),
        ({"cost_limit": 1.0, "learning_rate": float("nan")}, "learning_rate"),
        ({"cost_limit": 1.0, "learning_rate": 0.1, "initial": -1.0}, "initial"),
    ],
)
def test_bad_multiplier_settings_are_refused(kwargs: dict[str, float], name: str) -> None:
    with pytest.raises(InvalidParameterError, match=name):
        LagrangeMultiplier(**kwargs)


class _Costly(gym.Env):
    """Reward 1 and cost 1 at odd steps, 3-step episodes."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (1,))
    action_space = gym.spaces.Box(-1.0, 1.0, (1,))

    def reset(self, *, seed: int | None = None, options: Any = None) -> Any:
        self.t = 0
        return np.zeros(1, dtype=np.float32), {}

    def step(self, action: Any) -> Any:
        self.t += 1
        cost = float(self.t % 2)
        return np.zeros(1, dtype=np.float32), 1.0, self.t == 3, False, {"cost": cost}


def test_the_reward_is_penalised_and_the_episode_costs_are_kept() -> None:
    lam = LagrangeMultiplier(cost_limit=0.0, learning_rate=1.0, initial=3.0)
    venv = LagrangianReward(DummyVecEnv([_Costly, _Costly]), lam)
    venv.reset()
    rewards = []
    for _ in range(3):
        _, r, _, _ = venv.step(np.zeros((2, 1), dtype=np.float32))
        rewards.append(r)
    # (r − λ c) / (1 + λ) with λ = 3: cost 1 → (1 − 3) / 4, cost 0 → 1 / 4
    np.testing.assert_allclose(rewards, [[-0.5, -0.5], [0.25, 0.25], [-0.5, -0.5]])
    assert venv.pop_episode_costs() == [2.0, 2.0] and venv.pop_episode_costs() == []
    lam.update([2.0, 2.0])
    assert lam.value == 5.0
