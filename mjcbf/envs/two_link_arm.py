"""``mjcbf/TwoLinkArm-v0``: the paper's point-mass 2-link arm as a Gymnasium MuJoCo environment."""

from __future__ import annotations

from importlib import resources
from typing import Any

import mujoco
import numpy as np
from gymnasium import spaces
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv
from numpy.typing import NDArray

from mjcbf.envs.cost import PhysicsStepCost
from mjcbf.envs.model import ArmParameters, build_model
from mjcbf.envs.scenarios import get_scenario
from mjcbf.errors import InvalidParameterError
from mjcbf.safety import kernels
from mjcbf.safety.barriers import Sphere, pack_obstacles

_DEFAULT_SIZE = 640, 480
_OBS_DIM = 13  # cos q (2), sin q (2), q̇ (2), r (2), end effector (2), obstacle centre (2), radius
_RESET_MARGIN = 0.05  # [m] a sampled start keeps at least this distance from the obstacle surface
_MAX_RESET_TRIES = 1000
_RESET_SPEED = 0.1  # [rad/s] plain resets draw q̇ uniformly in [-0.1, 0.1]^2
_RESET_HEADWAY = 1.8  # [s] plain resets keep V − τ ‖ṗ‖ ≥ margin: h̃ ≥ margin for any τ_d ≤ 1.8 s
_MAX_SPEED = 1e4  # [rad/s] observation bound on q̇ (far beyond what the torque scale reaches)
_MAX_COORD = 1e3  # [m] observation bound on the obstacle's centre and radius

Array = NDArray[np.float64]


def wrap_angle(angle: Array) -> Array:
    """Wrap angles to [-π, π) [rad]."""
    return np.asarray((angle + np.pi) % (2.0 * np.pi) - np.pi, dtype=np.float64)


def _quat_z(angle: float) -> Array:
    return np.array([np.cos(angle / 2.0), 0.0, 0.0, np.sin(angle / 2.0)])


# PhysicsStepCost.step returns info of our own (mypy: not MujocoEnv.step's signature)
class TwoLinkArmEnv(PhysicsStepCost, MujocoEnv):  # type: ignore[misc]
    """Planar point-mass 2-link arm with a spherical keep-out region (Farras & Hatanaka, Sec. 4-5).

    ## Description

    The arm of the paper's Sec. 4.1 (`mjcbf/TwoLinkArm-v0`): two links of lengths L1, L2 in the
    arm's x-y plane, point masses M1 at the elbow and M2 at the tip, a motor at each hinge. A sphere
    (centre y_o, radius δ_o) is the keep-out region of the end effector, the tip p. Its defaults are
    those of Sec. 5.1: 1 kg, 1 m, RK4 at 1 ms, one physics step per env step, no gravity. V, the
    distance from p to the obstacle's surface [m], is recomputed from qpos after every physics step
    (`surface_distance`); `obstacles` is the keep-out region for a filter or
    `mjcbf.SafeActionWrapper`. Render modes: `human`, `rgb_array`, `depth_array`.

    ## Action Space

    `Box(-1.0, 1.0, (2,), float64)`: the normalized ctrl, one per motor; joint torque
    τ = gear × ctrl [N m] (gear 100 by default). MuJoCo clamps ctrl to [-1, 1].

    | Index | Action | Min | Max | Unit |
    |---|---|---|---|---|
    | 0 | shoulder ctrl (`shoulder_motor`, τ₁ = gear × ctrl) | -1 | 1 | – |
    | 1 | elbow ctrl (`elbow_motor`, τ₂ = gear × ctrl) | -1 | 1 | – |

    ## Observation Space

    `Box(low, high, (13,), float64)`, with low and high per index (the default arguments; the
    end effector's bounds are ±(l1 + l2)):

    | Index | Observation | Min | Max | Unit |
    |---|---|---|---|---|
    | 0 | cos q₁ (shoulder angle) | -1 | 1 | – |
    | 1 | cos q₂ (elbow angle, relative to link 1) | -1 | 1 | – |
    | 2 | sin q₁ | -1 | 1 | – |
    | 3 | sin q₂ | -1 | 1 | – |
    | 4 | q̇₁ | -1e4 | 1e4 | rad/s |
    | 5 | q̇₂ | -1e4 | 1e4 | rad/s |
    | 6 | reference r₁ | -π | π | rad |
    | 7 | reference r₂ | -π | π | rad |
    | 8 | end-effector position x | -2 | 2 | m |
    | 9 | end-effector position y | -2 | 2 | m |
    | 10 | obstacle centre y_o, x | -1e3 | 1e3 | m |
    | 11 | obstacle centre y_o, y | -1e3 | 1e3 | m |
    | 12 | obstacle radius δ_o | 0 | 1e3 | m |

    ## Rewards

    reward = `reward_tracking` + `reward_ctrl` = -(‖wrap(q - r)‖² + c ‖ctrl‖²), the soft
    objective (4) with a control cost:

    - `reward_tracking` = -‖wrap(q - r)‖² [rad²], each angle error wrapped to [-π, π);
    - `reward_ctrl` = -c ‖ctrl‖², c = `ctrl_cost_weight`.

    `info` of a step: `reward_tracking`, `reward_ctrl`, `V` (end effector to obstacle surface [m]
    after the step), `cost` (1.0 if V < 0 after any physics step of this env step, else 0.0) and
    `violation_steps` (how many of its physics steps ended with V < 0). `info` of a reset: `V` and
    `cost` (1.0 if the start is inside the obstacle).

    ## Starting State

    `reset(options={"scenario": "paper"})` (or `"paper-vertical"`) starts the exact set-up of
    Sec. 5.1 (`mjcbf.envs.scenarios`: its q(0), q̇(0), reference, obstacle and gravity). A plain
    reset samples q ~ U(-π, π)² and q̇ ~ U(-0.1, 0.1)² rad/s until V - 1.8 s × ‖ṗ‖ ≥ 0.05 m
    (h̃ ≥ 0.05 m for any τ_d ≤ 1.8 s), a random reference r ~ U(-π, π)² and, with
    `randomize_obstacle=True`, a random obstacle (centre at a uniform angle, at U(0.35, 0.9) ×
    (l1 + l2) from the shoulder; radius U(0.05, 0.15) × (l1 + l2)); otherwise the obstacle is
    `obstacle_center`, `obstacle_radius`. All of it is deterministic given the seed.

    ## Episode End

    ### Termination

    The episode never terminates: entering the obstacle is reported (`info["cost"]`), not ended.

    ### Truncation

    `max_episode_steps=60000` env steps (registered): the paper's 60 s at the default 1 ms control
    period.

    ## Arguments

    Any of them can be given to `gymnasium.make`, e.g.
    `gymnasium.make("mjcbf/TwoLinkArm-v0", gravity=9.81)`.

    Args:
        m1: Point mass M1 at the elbow [kg].
        m2: Point mass M2 at the tip [kg].
        l1: Length L1 of link 1 [m].
        l2: Length L2 of link 2 [m].
        gravity: Gravitational acceleration along -y of the arm's plane [m/s²]; 0 = horizontal
            (a paper scenario's reset sets its own).
        timestep: Physics step [s].
        integrator: "rk4" (default), "euler", "implicit" or "implicitfast".
        obstacle_center: Centre y_o of the obstacle, shape (2,) [m].
        obstacle_radius: Radius δ_o of the obstacle [m].
        gear: Torque scale [N m per unit ctrl].
        frame_skip: Physics steps per env step (the control period is timestep × frame_skip).
        ctrl_cost_weight: c of the control cost.
        randomize_obstacle: Draw the obstacle at every plain reset; `obstacles` is then the
            model's geom, `(mjcbf.Geom("obstacle_geom"),)`, which a filter follows.
        render_mode: None, "human", "rgb_array" or "depth_array".
        width: Width of rendered images [px].
        height: Height of rendered images [px].
        camera_name: The camera of rendered images.

    ## Version History

    * v0: the initial version (Sec. 5.1 of the paper).
    """

    metadata: dict[str, Any] = {  # noqa: RUF012  (Gymnasium's convention)
        "render_modes": ["human", "rgb_array", "depth_array"],
        "render_fps": 1000,
    }

    def __init__(
        self,
        m1: float = 1.0,
        m2: float = 1.0,
        l1: float = 1.0,
        l2: float = 1.0,
        gravity: float = 0.0,
        timestep: float = 0.001,
        integrator: str = "rk4",
        obstacle_center: tuple[float, float] = (0.0, -2.0),
        obstacle_radius: float = 0.2,
        gear: float = 100.0,
        frame_skip: int = 1,
        ctrl_cost_weight: float = 1e-3,
        randomize_obstacle: bool = False,
        render_mode: str | None = None,
        width: int = _DEFAULT_SIZE[0],
        height: int = _DEFAULT_SIZE[1],
        camera_name: str | None = "overview",
    ) -> None:
        self.params = ArmParameters(
            m1=m1,
            m2=m2,
            l1=l1,
            l2=l2,
            gravity=gravity,
            timestep=timestep,
            integrator=integrator,
            obstacle_center=obstacle_center,
            obstacle_radius=obstacle_radius,
            gear=gear,
        )
        if int(frame_skip) != frame_skip or frame_skip < 1:
            raise InvalidParameterError(f"frame_skip must be an integer >= 1, got {frame_skip!r}")
        if not np.isfinite(ctrl_cost_weight) or ctrl_cost_weight < 0:
            raise InvalidParameterError(
                f"ctrl_cost_weight must be a finite number >= 0, got {ctrl_cost_weight!r}"
            )
        self.ctrl_cost_weight = float(ctrl_cost_weight)
        self.randomize_obstacle = bool(randomize_obstacle)
        self.metadata = {
            **type(self).metadata,
            "render_fps": round(1.0 / (timestep * frame_skip)),
        }
        self.reference = np.zeros(2)
        self.obstacle_center = np.array(self.params.obstacle_center, dtype=np.float64)
        self.obstacle_radius = self.params.obstacle_radius
        self._scenario_options: dict[str, Any] = {}
        self._violation_steps = 0  # physics steps with V < 0 in the current env step
        asset = resources.files("mjcbf.assets").joinpath("two_link_arm.xml")
        MujocoEnv.__init__(
            self,
            str(asset),
            int(frame_skip),
            observation_space=self._observation_space(),
            render_mode=render_mode,
            width=width,
            height=height,
            camera_name=camera_name,
        )
        self._site_id = self.model.site("end_effector").id
        self._obstacle_mocap = int(self.model.body("obstacle").mocapid[0])
        self._obstacle_geom = self.model.geom("obstacle_geom").id
        self._ref1_mocap = int(self.model.body("reference_link1").mocapid[0])
        self._ref2_mocap = int(self.model.body("reference_link2").mocapid[0])
        # the obstacle as the filter's kernel reads it, refreshed from the attributes at each use
        self._packed = pack_obstacles((Sphere(self.params.obstacle_center, self.obstacle_radius),))

    def _observation_space(self) -> spaces.Box:
        reach = self.params.l1 + self.params.l2
        high = np.array(
            [1, 1, 1, 1, _MAX_SPEED, _MAX_SPEED, np.pi, np.pi, reach, reach] + [_MAX_COORD] * 3,
            dtype=np.float64,
        )
        low = -high
        low[-1] = 0.0
        return spaces.Box(low, high, shape=(_OBS_DIM,), dtype=np.float64)

    # --- MujocoEnv hooks -------------------------------------------------------------------
    def _initialize_simulation(self) -> tuple[mujoco.MjModel, mujoco.MjData]:
        model = build_model(self.params)
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)
        return model, mujoco.MjData(model)

    def _set_action_space(self) -> spaces.Box:
        low, high = self.model.actuator_ctrlrange.copy().T
        self.action_space = spaces.Box(low=low, high=high, dtype=np.float64)
        return self.action_space

    # --- quantities -----------------------------------------------------------------------
    @property
    def q(self) -> Array:
        """Joint angles [rad]. Shape (2,)."""
        return self.data.qpos.copy()

    def end_effector(self) -> Array:
        """End-effector position in the arm's plane, from the current qpos [m]. Shape (2,)."""
        mujoco.mj_kinematics(self.model, self.data)
        return self.data.site_xpos[self._site_id, :2].copy()

    def surface_distance(self) -> float:
        """V = ‖p - y_o‖ - δ_o, recomputed from qpos by forward kinematics [m] for the current
        ``obstacle_center`` and ``obstacle_radius``, by the filter's own kernel (the one place V
        of a point and a sphere is computed)."""
        self._packed.geoms[0, :2] = self.obstacle_center
        self._packed.sizes[0] = self.obstacle_radius
        return float(kernels.min_distance(self.end_effector(), *self._packed))

    @property
    def obstacles(self) -> tuple[Any, ...]:
        """The keep-out region for a filter or wrapper.

        With ``randomize_obstacle=True`` the env moves and resizes its obstacle at every reset,
        so this is the model's geom, ``(mjcbf.Geom("obstacle_geom"),)``, which a filter follows
        (its pose and size are read at every call). Otherwise the obstacle is fixed and this is
        the current ``(mjcbf.Sphere,)`` (the paper's compiled path). A ``Sphere`` is fixed by
        definition: a filter built with it keeps guarding it wherever the env puts its own."""
        if self.randomize_obstacle:
            from mjcbf.safety.geometry import Geom

            return (Geom("obstacle_geom"),)
        return (Sphere(center=tuple(self.obstacle_center), radius=self.obstacle_radius),)

    def _get_obs(self) -> Array:
        q = self.data.qpos
        return np.concatenate(
            [
                np.cos(q),
                np.sin(q),
                self.data.qvel,
                self.reference,
                self.end_effector(),
                self.obstacle_center,
                [self.obstacle_radius],
            ]
        )

    # --- Gymnasium API ----------------------------------------------------------------------
    def _reward_terms(self) -> dict[str, float]:
        """The terms of the reward after a step, each reported in ``info``; the reward is their
        sum: tracking -‖wrap(q - r)‖² [rad²] and control cost -c ‖ctrl‖²."""
        tracking = float(np.sum(wrap_angle(self.data.qpos - self.reference) ** 2))
        ctrl = float(np.sum(np.square(self.data.ctrl)))
        return {"reward_tracking": -tracking, "reward_ctrl": -self.ctrl_cost_weight * ctrl}

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Array, dict[str, Any]]:
        self._scenario_options = dict(options or {})
        return super().reset(seed=seed, options=options)

    def reset_model(self) -> Array:
        name = self._scenario_options.get("scenario")
        gravity = self.params.gravity
        if name is not None:
            scenario = get_scenario(str(name))
            gravity = scenario.gravity
            self.obstacle_center = np.array(scenario.obstacle_center, dtype=np.float64)
            self.obstacle_radius = scenario.obstacle_radius
            self.reference = np.array(scenario.reference, dtype=np.float64)
            self._apply_obstacle()
            self.set_state(np.array(scenario.q0), np.array(scenario.qd0))
        else:
            self._sample_obstacle()
            self.reference = self.np_random.uniform(-np.pi, np.pi, size=2)
            self._sample_safe_start()
        self.model.opt.gravity[:] = (0.0, -gravity, 0.0)
        self._place_reference()
        mujoco.mj_forward(self.model, self.data)
        return self._get_obs()

    # --- helpers --------------------------------------------------------------------------
    def _sample_obstacle(self) -> None:
        if self.randomize_obstacle:
            reach = self.params.l1 + self.params.l2
            angle = self.np_random.uniform(-np.pi, np.pi)
            dist = self.np_random.uniform(0.35, 0.9) * reach
            self.obstacle_center = dist * np.array([np.cos(angle), np.sin(angle)])
            self.obstacle_radius = float(self.np_random.uniform(0.05, 0.15) * reach)
        else:
            self.obstacle_center = np.array(self.params.obstacle_center, dtype=np.float64)
            self.obstacle_radius = self.params.obstacle_radius
        self._apply_obstacle()

    def _apply_obstacle(self) -> None:
        self.data.mocap_pos[self._obstacle_mocap, :2] = self.obstacle_center
        self.model.geom_size[self._obstacle_geom, 0] = self.obstacle_radius

    def _sample_safe_start(self) -> None:
        jacp = np.zeros((3, self.model.nv))
        for _ in range(_MAX_RESET_TRIES):
            q = self.np_random.uniform(-np.pi, np.pi, size=2)
            qd = self.np_random.uniform(-_RESET_SPEED, _RESET_SPEED, size=2)
            self.set_state(q, qd)
            mujoco.mj_jacSite(self.model, self.data, jacp, None, self._site_id)
            speed = float(np.linalg.norm(jacp @ qd))
            if self.surface_distance() - _RESET_HEADWAY * speed >= _RESET_MARGIN:
                return
        raise InvalidParameterError(
            "could not sample a start outside the obstacle: the obstacle covers the workspace "
            f"(centre {self.obstacle_center.tolist()}, radius {self.obstacle_radius})"
        )

    def _place_reference(self) -> None:
        r1, r12 = self.reference[0], self.reference[0] + self.reference[1]
        elbow = self.params.l1 * np.array([np.cos(r1), np.sin(r1), 0.0])
        self.data.mocap_pos[self._ref1_mocap] = 0.0
        self.data.mocap_quat[self._ref1_mocap] = _quat_z(r1)
        self.data.mocap_pos[self._ref2_mocap] = elbow
        self.data.mocap_quat[self._ref2_mocap] = _quat_z(r12)
