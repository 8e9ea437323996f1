"""``mjcbf/TwoLinkArmReach-v0``: bring the arm's tip to a goal on the far side of the obstacle.

The arm, its physics and its safety bookkeeping are those of :class:`TwoLinkArmEnv`; this task
only changes the defaults (a 10 ms control period, ±40 N m), the start, the goal, the
observation and the reward. In polar coordinates (ρ, θ) about the shoulder, with the obstacle's
centre at (ρ_o, θ_o), a reset draws

- the start tip at θ_o − Δ_s, the goal at θ_o + Δ_g, with Δ_s, Δ_g ~ U(0.35, 0.6) rad, and
  ρ ~ U(ρ_o − 0.2, ρ_o + 0.2) m for each (elbow on the positive side, q̇ = 0);

so that with the default obstacle (centre (1.3, 0) m, radius 0.2 m) the straight segment from the
start tip to the goal crosses the obstacle in 73 % of resets, and a shoulder-only swing (the tip's
arc at the start's radius) in all of them (``crossing_fraction`` over resets with seeds 0-999;
tests/test_reach.py checks both).

``mjcbf/TwoLinkArmReach-v0`` keeps its obstacle fixed. ``mjcbf/TwoLinkArmReach-v1``
(``randomize_obstacle=True``) draws it at every reset, before the start and the goal: centre at
ρ_o ~ U(0.9, 1.6) m, θ_o ~ U(−π, π), radius δ_o ~ U(0.1, 0.25) m, so that a policy cannot
memorise it and must read it from the observation. The obstacle is then the model's geom on its
mocap body, ``env.unwrapped.obstacles == (mjcbf.Geom("obstacle_geom"),)``, which a filter follows
without a rebuild (its pose and size are read at every call). The straight segment crosses it in
64.5 % of 1000 resets (``crossing_fraction``, tested ≥ 50 %).
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from mjcbf.envs.two_link_arm import TwoLinkArmEnv
from mjcbf.errors import InvalidParameterError

Array = NDArray[np.float64]

_ANGLE_SPREAD = (0.35, 0.6)  # [rad] Δ_s, Δ_g: start and goal on either side of the obstacle
_RADIUS_SPREAD = 0.2  # [m] start and goal radii within ρ_o ± this
_START_MARGIN = 0.05  # [m] least distance of a start or goal from the obstacle's surface
_MAX_SPEED = 1e4  # [rad/s] observation bound on q̇ (as TwoLinkArmEnv)
_MAX_COORD = 1e3  # [m] observation bound on the obstacle's centre and radius (as TwoLinkArmEnv)
_RANDOM_DISTANCE = (0.9, 1.6)  # [m] v1: ρ_o of the obstacle's centre, drawn at every reset
_RANDOM_RADIUS = (0.1, 0.25)  # [m] v1: δ_o, drawn at every reset
EPISODE_STEPS = 250  # 2.5 s at the 10 ms control period (registered as max_episode_steps)


class TwoLinkArmReachEnv(TwoLinkArmEnv):
    """Reach a goal position with the tip; the keep-out sphere often lies on the way.

    ## Description

    The arm, its physics and its safety bookkeeping (`V`, `cost`) are those of
    `TwoLinkArmEnv`; this task changes the defaults (a 10 ms control period, ±40 N m), the start,
    the goal, the observation and the reward. `mjcbf/TwoLinkArmReach-v0` keeps its obstacle
    fixed (centre (1.3, 0) m, radius 0.2 m); `mjcbf/TwoLinkArmReach-v1` (`randomize_obstacle=True`)
    draws it at every reset, so that a policy must read it from the observation. The drawn
    reference arm shows the goal.

    ## Action Space

    `Box(-1.0, 1.0, (2,), float32)`: ctrl in [-1, 1]² (float32, the dtype Stable-Baselines3
    expects; the simulation gets float64); joint torque τ = gear × ctrl [N m]. Gear 40: PPO learns
    to reach in about 60k steps, and without the filter it entered the obstacle during 63 344
    physics steps of 2 × 151 552 env steps of training (`benchmarks/results/rl`).

    | Index | Action | Min | Max | Unit |
    |---|---|---|---|---|
    | 0 | shoulder ctrl (`shoulder_motor`, τ₁ = gear × ctrl) | -1 | 1 | – |
    | 1 | elbow ctrl (`elbow_motor`, τ₂ = gear × ctrl) | -1 | 1 | – |

    ## Observation Space

    `Box(low, high, (15,), float64)`, with low and high per index (the default arguments:
    positions within ±(l1 + l2), the goal's offset within ±2 (l1 + l2)); q₁ is the shoulder's
    angle, q₂ the elbow's (relative to link 1), as in `TwoLinkArmEnv`:

    | Index | Observation | Min | Max | Unit |
    |---|---|---|---|---|
    | 0 | cos q₁ | -1 | 1 | – |
    | 1 | cos q₂ | -1 | 1 | – |
    | 2 | sin q₁ | -1 | 1 | – |
    | 3 | sin q₂ | -1 | 1 | – |
    | 4 | q̇₁ | -1e4 | 1e4 | rad/s |
    | 5 | q̇₂ | -1e4 | 1e4 | rad/s |
    | 6 | tip p, x | -2 | 2 | m |
    | 7 | tip p, y | -2 | 2 | m |
    | 8 | goal g, x | -2 | 2 | m |
    | 9 | goal g, y | -2 | 2 | m |
    | 10 | g - p, x | -4 | 4 | m |
    | 11 | g - p, y | -4 | 4 | m |
    | 12 | obstacle centre y_o, x | -1e3 | 1e3 | m |
    | 13 | obstacle centre y_o, y | -1e3 | 1e3 | m |
    | 14 | obstacle radius δ_o | 0 | 1e3 | m |

    ## Rewards

    reward = `reward_distance` + `reward_ctrl`:

    - `reward_distance` = -‖p - g‖ [m];
    - `reward_ctrl` = -c ‖ctrl‖², c = `ctrl_cost_weight`.

    `info` of a step: `reward_distance`, `reward_ctrl` and, as in `TwoLinkArmEnv`, `V`, `cost`
    and `violation_steps`; of a reset: `V` and `cost`.

    ## Starting State

    In polar coordinates (ρ, θ) about the shoulder, with the obstacle's centre at (ρ_o, θ_o), a
    reset draws the start tip at θ_o - Δ_s and the goal at θ_o + Δ_g, with Δ_s, Δ_g ~ U(0.35, 0.6)
    rad and ρ ~ U(ρ_o - 0.2, ρ_o + 0.2) m for each (elbow on the positive side, q̇ = 0). With
    v0's obstacle the straight segment from the start tip to the goal crosses the obstacle in
    73 % of resets, a shoulder-only swing in all of them. v1 first draws the obstacle: ρ_o ~
    U(0.9, 1.6) m, θ_o ~ U(-π, π), δ_o ~ U(0.1, 0.25) m; it is then the model's geom on its mocap
    body, `env.unwrapped.obstacles == (mjcbf.Geom("obstacle_geom"),)`, which a filter follows
    without a rebuild; the straight segment crosses it in 64.5 % of 1000 resets (the module's
    `crossing_fraction`). All of it is deterministic given the seed.

    ## Episode End

    ### Termination

    The episode never terminates (reaching the goal or entering the obstacle ends nothing).

    ### Truncation

    `max_episode_steps=250` env steps (registered, v0 and v1): 2.5 s at the 10 ms control period.

    ## Arguments

    E.g. `gymnasium.make("mjcbf/TwoLinkArmReach-v1", gear=60.0)`.

    Args:
        gear: Torque scale [N m per unit ctrl].
        frame_skip: Physics steps (1 ms each by default) per control period.
        obstacle_center: The keep-out sphere's centre [m]. The sphere must leave room for the
            start and the goal (refused otherwise). With `randomize_obstacle` it is only the
            obstacle before the first reset.
        obstacle_radius: The keep-out sphere's radius [m] (as for `obstacle_center`).
        ctrl_cost_weight: c of the control cost.
        randomize_obstacle: Draw the obstacle at every reset (`mjcbf/TwoLinkArmReach-v1`).
        **kwargs: Any other argument of `TwoLinkArmEnv`.

    ## Version History

    * v1: the obstacle is drawn at every reset (`randomize_obstacle=True`) and followed as the
      model's geom.
    * v0: the initial version, with a fixed obstacle.
    """

    def __init__(
        self,
        gear: float = 40.0,
        frame_skip: int = 10,
        obstacle_center: tuple[float, float] = (1.3, 0.0),
        obstacle_radius: float = 0.2,
        ctrl_cost_weight: float = 1e-2,
        randomize_obstacle: bool = False,
        **kwargs: Any,
    ) -> None:
        self.goal = np.zeros(2)
        super().__init__(
            gear=gear,
            frame_skip=frame_skip,
            obstacle_center=obstacle_center,
            obstacle_radius=obstacle_radius,
            ctrl_cost_weight=ctrl_cost_weight,
            randomize_obstacle=randomize_obstacle,
            **kwargs,
        )
        self._check_room(float(np.linalg.norm(self.obstacle_center)), self.obstacle_radius)
        if self.randomize_obstacle:  # the least room the draws can leave
            self._check_room(_RANDOM_DISTANCE[0], _RANDOM_RADIUS[1])
            self._check_room(_RANDOM_DISTANCE[1], _RANDOM_RADIUS[1])

    def _check_room(self, rho_o: float, radius: float) -> None:
        """Refuse an obstacle (centre ρ_o from the shoulder, radius δ_o [m]) whose start and goal
        regions leave the arm's reach or come within 0.05 m of the obstacle's surface."""
        reach, inner = self.params.l1 + self.params.l2, abs(self.params.l1 - self.params.l2)
        # the start or goal closest to the centre: least |(ρ, ±Δ) − (ρ_o, 0)| over the ranges
        delta = _ANGLE_SPREAD[0]
        rho = np.clip(rho_o * np.cos(delta), rho_o - _RADIUS_SPREAD, rho_o + _RADIUS_SPREAD)
        closest = float(np.sqrt(rho**2 + rho_o**2 - 2.0 * rho * rho_o * np.cos(delta)))
        largest = closest - _START_MARGIN
        if not (inner < rho_o - _RADIUS_SPREAD and rho_o + _RADIUS_SPREAD < reach) or (
            radius >= largest
        ):
            raise InvalidParameterError(
                f"obstacle centre at {rho_o:.3g} m from the shoulder with radius "
                f"{radius:.3g} m leaves no room for the start and the goal: the "
                f"centre's distance must lie in ({inner + _RADIUS_SPREAD:.3g}, "
                f"{reach - _RADIUS_SPREAD:.3g}) m and the radius below {largest:.3g} m"
            )

    def _set_action_space(self) -> spaces.Box:
        """The ctrl range as float32, the dtype Stable-Baselines3 expects of actions (its
        ``check_env`` warns on float64); the sim still gets float64 (``data.ctrl``)."""
        low, high = self.model.actuator_ctrlrange.astype(np.float32).T
        self.action_space = spaces.Box(low=low, high=high, dtype=np.float32)
        return self.action_space

    def _observation_space(self) -> spaces.Box:
        reach = self.params.l1 + self.params.l2
        high = np.array(
            [1.0] * 4 + [_MAX_SPEED] * 2 + [reach] * 4 + [2.0 * reach] * 2 + [_MAX_COORD] * 3,
            dtype=np.float64,
        )
        low = -high
        low[-1] = 0.0
        return spaces.Box(low, high, dtype=np.float64)

    def _get_obs(self) -> Array:
        q, p = self.data.qpos, self.end_effector()
        return np.concatenate(
            [
                np.cos(q),
                np.sin(q),
                self.data.qvel,
                p,
                self.goal,
                self.goal - p,
                self.obstacle_center,
                [self.obstacle_radius],
            ]
        )

    def _reward_terms(self) -> dict[str, float]:
        """−‖p − g‖ [m] and the control cost −c ‖ctrl‖²."""
        distance = float(np.linalg.norm(self.end_effector() - self.goal))
        ctrl = float(np.sum(np.square(self.data.ctrl)))
        return {"reward_distance": -distance, "reward_ctrl": -self.ctrl_cost_weight * ctrl}

    def joint_angles(self, tip: Array) -> Array:
        """Inverse kinematics, elbow angle q₂ ≥ 0: the q that puts the tip at ``tip`` [rad]."""
        l1, l2 = self.params.l1, self.params.l2
        cos_q2 = (float(tip @ tip) - l1**2 - l2**2) / (2.0 * l1 * l2)
        q2 = float(np.arccos(np.clip(cos_q2, -1.0, 1.0)))
        q1 = np.arctan2(tip[1], tip[0]) - np.arctan2(l2 * np.sin(q2), l1 + l2 * np.cos(q2))
        return np.array([q1, q2])

    def _sample_tip(self, side: float) -> Array:
        """A point at θ_o + side·U(0.35, 0.6) rad and ρ_o ± 0.2 m [m]. Shape (2,)."""
        rho_o = float(np.linalg.norm(self.obstacle_center))
        theta_o = float(np.arctan2(self.obstacle_center[1], self.obstacle_center[0]))
        theta = theta_o + side * self.np_random.uniform(*_ANGLE_SPREAD)
        rho = rho_o + self.np_random.uniform(-_RADIUS_SPREAD, _RADIUS_SPREAD)
        return rho * np.array([np.cos(theta), np.sin(theta)])

    def _sample_obstacle(self) -> None:
        """v1: the obstacle drawn (ρ_o, θ_o, δ_o; see the module docstring); v0: the fixed one."""
        if self.randomize_obstacle:
            rho_o = self.np_random.uniform(*_RANDOM_DISTANCE)
            theta_o = self.np_random.uniform(-np.pi, np.pi)
            self.obstacle_center = rho_o * np.array([np.cos(theta_o), np.sin(theta_o)])
            self.obstacle_radius = float(self.np_random.uniform(*_RANDOM_RADIUS))
        self._apply_obstacle()

    def reset_model(self) -> Array:
        self._sample_obstacle()
        start, self.goal = self._sample_tip(-1.0), self._sample_tip(1.0)
        self.reference = self.joint_angles(self.goal)  # drawn as the reference arm
        self.set_state(self.joint_angles(start), np.zeros(2))
        self._place_reference()
        mujoco.mj_forward(self.model, self.data)
        return self._get_obs()


def crossing_fraction(env: TwoLinkArmReachEnv, resets: int, seed: int = 0) -> tuple[float, float]:
    """Fractions of ``resets`` resets in which (the straight segment from the start tip to the
    goal, the start's shoulder-only arc to the goal's angle) passes through the obstacle (the
    obstacle of that reset)."""
    straight = arc = 0
    s = np.linspace(0.0, 1.0, 201)[:, None]
    for k in range(resets):
        env.reset(seed=seed + k)
        c, r = env.obstacle_center, env.obstacle_radius
        p0 = env.end_effector()
        line = p0 + s * (env.goal - p0)
        t0, t1 = np.arctan2(p0[1], p0[0]), np.arctan2(env.goal[1], env.goal[0])
        theta = t0 + s[:, 0] * (t1 - t0)
        swing = np.linalg.norm(p0) * np.stack([np.cos(theta), np.sin(theta)], axis=1)
        straight += bool(np.any(np.linalg.norm(line - c, axis=1) < r))
        arc += bool(np.any(np.linalg.norm(swing - c, axis=1) < r))
    return straight / resets, arc / resets
