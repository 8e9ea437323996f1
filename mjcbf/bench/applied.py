"""Training on the applied action: PPO learns from the u the filter applied, not the û it proposed.

Behind ``SafeActionWrapper`` the env executes u = filter(û), not the action û that PPO sampled.
By default PPO stores û and its log-probability, so the policy is credited with the outcome of an
action it did not take. :class:`TrainOnApplied` replaces, at every env step and before PPO stores
the transition, the stored action by u (``info["cbf"]["action"]``) and its log-probability by
log π_old(u | s) under the policy that collected the rollout, so PPO's ratio
π_θ(u | s) / π_old(u | s) is that of the executed action (the action replacement of e.g.
Cheng et al., "End-to-End Safe Reinforcement Learning through Barrier Functions", AAAI 2019, who
train on the filtered action).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback


class TrainOnApplied(BaseCallback):
    """An SB3 on-policy callback: the rollout's actions and log-probabilities become those of the
    applied u (see the module docstring). It edits, in place, the ``actions`` and ``log_probs``
    that ``OnPolicyAlgorithm.collect_rollouts`` passes to its buffer right after the callback."""

    def _on_step(self) -> bool:
        actions, log_probs = self.locals["actions"], self.locals["log_probs"]
        applied = np.stack([np.asarray(info["cbf"]["action"]) for info in self.locals["infos"]])
        actions[...] = applied.reshape(actions.shape).astype(actions.dtype)
        policy: Any = self.model.policy  # an ActorCriticPolicy (on-policy algorithms)
        with torch.no_grad():
            _, log_prob, _ = policy.evaluate_actions(
                self.locals["obs_tensor"], torch.as_tensor(actions, device=log_probs.device)
            )
        log_probs.copy_(log_prob.reshape(log_probs.shape))
        return True
