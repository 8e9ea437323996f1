"""PPO-Lagrangian on Stable-Baselines3: the safe-RL baseline of ``mjcbf bench rl``.

The constrained problem and its Lagrangian (Altman 1999; Ray, Achiam & Amodei 2019, "Benchmarking
Safe Exploration in Deep Reinforcement Learning", the PPO-Lagrangian of Safety Gym and OmniSafe):

    max_π J_r(π)  s.t.  J_c(π) ≤ d       →       min_{λ ≥ 0} max_π  J_r(π) − λ (J_c(π) − d),

J_r the expected episode return, J_c the expected episode cost (the sum of the env step's
``info["cost"]``: 1 for a step with a violating physics step) and d the cost limit. As in Reward
Constrained Policy Optimization (Tessler, Mankowitz & Mannor, ICLR 2019), PPO maximises the
penalised reward r − λ c with its one critic, scaled by 1/(1 + λ) as Safety Gym scales its
objective so that the reward's size stays bounded as λ grows; and after every PPO rollout λ takes
one step of projected dual ascent on the episodes that ended in it:

    λ ← max(0, λ + η_λ (Ĵ_c − d)),

Ĵ_c their mean episode cost and η_λ the multiplier's learning rate.

:class:`LagrangianReward` (a ``VecEnvWrapper``) applies the penalty and keeps the episode costs;
:class:`DualAscent` (a callback) updates λ at the end of each rollout. The true return stays in
SB3's ``Monitor`` (``info["episode"]``), which is inside the vector env.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from mjcbf.errors import InvalidParameterError

Array = NDArray[np.float64]


class LagrangeMultiplier:
    """λ ≥ 0 of the cost constraint J_c ≤ d, updated by projected dual ascent.

    Args:
        cost_limit: d, the episode cost allowed [violating env steps per episode], ≥ 0.
        learning_rate: η_λ [1 per unit of episode cost], > 0.
        initial: λ at the start, ≥ 0.
    """

    def __init__(self, cost_limit: float, learning_rate: float, initial: float = 0.0) -> None:
        for name, value, ok in (
            ("cost_limit", cost_limit, cost_limit >= 0.0),
            ("learning_rate", learning_rate, learning_rate > 0.0),
            ("initial", initial, initial >= 0.0),
        ):
            if not (math.isfinite(value) and ok):
                raise InvalidParameterError(
                    f"{name} of the Lagrange multiplier must be a finite number "
                    f"{'> 0' if name == 'learning_rate' else '>= 0'}, got {value!r}"
                )
        self.cost_limit, self.learning_rate = float(cost_limit), float(learning_rate)
        self.value = float(initial)
        self.history: list[float] = [self.value]  # λ after each update, the initial one first

    def update(self, episode_costs: list[float]) -> float:
        """One step λ ← max(0, λ + η_λ (mean(episode_costs) − d)); no step without an episode.
        Returns λ."""
        if episode_costs:
            mean_cost = float(np.mean(episode_costs))
            self.value = max(0.0, self.value + self.learning_rate * (mean_cost - self.cost_limit))
        self.history.append(self.value)
        return self.value


class LagrangianReward(VecEnvWrapper):
    """Rewards (r − λ c) / (1 + λ), c = ``info["cost"]``; the costs of the episodes that end are
    kept for the multiplier's next update (:meth:`pop_episode_costs`)."""

    def __init__(self, venv: VecEnv, multiplier: LagrangeMultiplier) -> None:
        super().__init__(venv)
        self.multiplier = multiplier
        self._running = np.zeros(venv.num_envs)
        self._ended: list[float] = []

    def reset(self) -> Any:
        self._running[:] = 0.0
        return self.venv.reset()

    def step_wait(self) -> Any:
        obs, rewards, dones, infos = self.venv.step_wait()
        costs = np.array([float(info["cost"]) for info in infos])
        self._running += costs
        for i in np.flatnonzero(dones):
            self._ended.append(float(self._running[i]))
            self._running[i] = 0.0
        lam = self.multiplier.value
        return obs, (rewards - lam * costs) / (1.0 + lam), dones, infos

    def pop_episode_costs(self) -> list[float]:
        """The costs of the episodes that ended since the last call."""
        ended, self._ended = self._ended, []
        return ended


class DualAscent(BaseCallback):
    """At the end of each PPO rollout, one dual-ascent step of the wrapper's multiplier on the
    episodes that ended in the rollout (``LagrangeMultiplier.update``)."""

    def __init__(self, reward: LagrangianReward) -> None:
        super().__init__()
        self.reward = reward

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        self.reward.multiplier.update(self.reward.pop_episode_costs())
