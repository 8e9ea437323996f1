"""``mjcbf/Arm7-v0``: a 7-DoF arm with position servos and a box keep-out region, in MuJoCo."""

from __future__ import annotations

from importlib import resources
from typing import Any

import mujoco
import numpy as np
from gymnasium import spaces
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv
from numpy.typing import NDArray

from mjcbf.envs.cost import PhysicsStepCost
from mjcbf.errors import InvalidParameterError, UnknownNameError
from mjcbf.safety.geometry import Geom
from mjcbf.safety.monitor import SafetyMonitor

EPISODE_STEPS = 100  # env steps per episode (2 s at the default frame_skip of 10 x 2 ms)

_DEFAULT_SIZE = 640, 480
_TIMESTEP = 0.002  # [s] the asset's physics step (option timestep in arm7.xml)
_NJ = 7
# qpos (7), qvel (7), end effector (3), goal (3), box centre (3), cos/sin yaw (2), half-sizes (3)
_OBS_DIM = 28
_ROBOT_GEOMS = tuple(f"link{i}_geom" for i in range(1, _NJ + 1))
_BASE_GEOM = "base_geom"
_OBSTACLE_GEOM = "obstacle"
_DISTMAX = 10.0  # [m] mj_geomDistance looks no further (distances beyond it read as 10 m)
_RESET_FRACTION = 0.7  # plain resets draw each joint uniformly in the middle 70 % of its range
_RESET_SPEED = 0.1  # [rad/s] plain resets draw q̇ uniformly in [-0.1, 0.1]^7
_OBSTACLE_MARGIN = 0.05  # [m] a sampled start keeps every link this far from the box
_SELF_MARGIN = 0.01  # [m] ... non-adjacent links (and the pedestal) this far from each other
_MIN_EE_HEIGHT = 0.05  # [m] ... and the end effector above this height
_OBSTACLE_RADIUS = 0.35, 0.65  # [m] box centre: distance from the base's z axis
_OBSTACLE_HEIGHT = 0.15, 0.8  # [m] box centre: height above the floor
_OBSTACLE_AZIMUTH = np.pi / 2  # [rad] box centre: azimuth in [-π/2, π/2] (in front, +x)
_SHOULDER = np.array([0.0, 0.0, 0.43])  # [m] joint2's axis in the world (the reach sphere's centre)
_GOAL_REACH = 0.85  # [m] a sampled goal lies within this distance of the shoulder
_GOAL_BEYOND = 0.15, 0.35  # [m] ... this far past the box centre along start → centre
_GOAL_JITTER = 0.05  # [m] ... plus a uniform offset in [-0.05, 0.05]^3
_GOAL_MIN_HEIGHT = 0.1  # [m] ... above this height
_GOAL_MIN_RADIUS = 0.2  # [m] ... this far from the base's z axis
_GOAL_BOX_MARGIN = 0.05  # [m] ... and this far outside the box
_GOAL_TRIES = 20  # goal draws per start before the start is drawn again
_MAX_RESET_TRIES = 1000
_MAX_SPEED = 1e4  # [rad/s] observation bound on q̇ (far beyond what the servos reach)
_MAX_COORD = 10.0  # [m] observation bound on positions; option positions must lie within it
_QPOS_SLACK = np.pi  # [rad] observation bound on q: the joint range widened by π each side
_IK_ITERATIONS = 200
_IK_DAMPING = 0.05  # [m] damped least squares: λ in (J Jᵀ + λ² I)⁻¹
_IK_TOLERANCE = 1e-4  # [m] stop once the end effector is this close to the point
_OPTION_KEYS = ("obstacle_pos", "obstacle_yaw", "qpos", "qvel", "goal")

Array = NDArray[np.float64]


def _quat_z(angle: float) -> Array:
    return np.array([np.cos(angle / 2.0), 0.0, 0.0, np.sin(angle / 2.0)])


def _rot_z(angle: float) -> Array:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _vector_option(options: dict[str, Any], key: str, size: int) -> Array | None:
    if key not in options:
        return None
    try:
        value = np.array(options[key], dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise InvalidParameterError(
            f"options[{key!r}] must be {size} finite numbers, got {options[key]!r}"
        ) from err
    if value.shape != (size,) or not np.all(np.isfinite(value)):
        raise InvalidParameterError(
            f"options[{key!r}] must be {size} finite numbers (shape ({size},)), got "
            f"{options[key]!r} (shape {value.shape})"
        )
    return value


# PhysicsStepCost.step returns info of our own (mypy: not MujocoEnv.step's signature)
class Arm7Env(PhysicsStepCost, MujocoEnv):  # type: ignore[misc]
    """A 7-DoF arm (hinges z, y, z, y, z, y, z; 0.98 m from shoulder to tool) whose position servos
    track joint targets, with a box keep-out region moved at every reset.

    ## Description

    `mjcbf/Arm7-v0`: the model is `mjcbf/assets/arm7.xml` (Euler at 2 ms, gravity 9.81 m/s²
    along -z), one collision capsule per link (`link1_geom` .. `link7_geom`, `robot_geoms`) and a
    box on a mocap body (`obstacle`, `obstacle_geom`) that never makes contact: a keep-out region
    for a filter. Each joint has a position servo, force kp (q* - q) - kv q̇ within its
    forcerange (±80 N m at the shoulder, ±60 at joints 3-4, ±30 and ±20 at the wrist).
    `mjcbf/Arm7Reach-v0` is the same arm with `normalized_actions=True`, for RL. V, the minimum
    signed distance from the links' capsules to the box [m], is recomputed from qpos after every
    physics step (`surface_distance`, the wrapper's own ground truth,
    `mjcbf.safety.monitor.SafetyMonitor`). Render modes: `human`, `rgb_array`, `depth_array`.

    ## Action Space

    - `mjcbf/Arm7-v0`: `Box(low, high, (7,), float32)`: position targets q* [rad] in the
      actuators' ctrlrange (= the joint ranges), low and high per index below (the float32
      bounds rounded inwards, so every action is a ctrl inside ctrlrange).
    - `mjcbf/Arm7Reach-v0`: `Box(-1.0, 1.0, (7,), float32)`: ctrl in [-1, 1]⁷, the target
      q* = c + s·ctrl with c, s the centre and half-width of each joint range (`servo_target`):
      each servo is then MuJoCo's affine actuator with gain kp·s and bias (kp·c, -kp, -kv), the
      same force kp (q* - q) - kv q̇, the same forcerange.

    | Index | Action (`mjcbf/Arm7-v0`'s bounds) | Min | Max | Unit |
    |---|---|---|---|---|
    | 0 | q*₁, `actuator1` (joint1, about z) | -2.9 | 2.9 | rad |
    | 1 | q*₂, `actuator2` (joint2, about y) | -1.8 | 1.8 | rad |
    | 2 | q*₃, `actuator3` (joint3, about z) | -2.9 | 2.9 | rad |
    | 3 | q*₄, `actuator4` (joint4, about y) | -3.0 | -0.1 | rad |
    | 4 | q*₅, `actuator5` (joint5, about z) | -2.9 | 2.9 | rad |
    | 5 | q*₆, `actuator6` (joint6, about y) | -1.9 | 1.9 | rad |
    | 6 | q*₇, `actuator7` (joint7, about z) | -2.9 | 2.9 | rad |

    ## Observation Space

    `Box(low, high, (28,), float64)`, with low and high per index (q: the joint range widened by π
    on each side):

    | Index | Observation | Min | Max | Unit |
    |---|---|---|---|---|
    | 0 | q₁ | -2.9 - π | 2.9 + π | rad |
    | 1 | q₂ | -1.8 - π | 1.8 + π | rad |
    | 2 | q₃ | -2.9 - π | 2.9 + π | rad |
    | 3 | q₄ | -3.0 - π | -0.1 + π | rad |
    | 4 | q₅ | -2.9 - π | 2.9 + π | rad |
    | 5 | q₆ | -1.9 - π | 1.9 + π | rad |
    | 6 | q₇ | -2.9 - π | 2.9 + π | rad |
    | 7 | q̇₁ | -1e4 | 1e4 | rad/s |
    | 8 | q̇₂ | -1e4 | 1e4 | rad/s |
    | 9 | q̇₃ | -1e4 | 1e4 | rad/s |
    | 10 | q̇₄ | -1e4 | 1e4 | rad/s |
    | 11 | q̇₅ | -1e4 | 1e4 | rad/s |
    | 12 | q̇₆ | -1e4 | 1e4 | rad/s |
    | 13 | q̇₇ | -1e4 | 1e4 | rad/s |
    | 14 | end-effector position x | -10 | 10 | m |
    | 15 | end-effector position y | -10 | 10 | m |
    | 16 | end-effector position z | -10 | 10 | m |
    | 17 | goal x | -10 | 10 | m |
    | 18 | goal y | -10 | 10 | m |
    | 19 | goal z | -10 | 10 | m |
    | 20 | box centre x | -10 | 10 | m |
    | 21 | box centre y | -10 | 10 | m |
    | 22 | box centre z | -10 | 10 | m |
    | 23 | cos of the box's yaw | -1 | 1 | – |
    | 24 | sin of the box's yaw | -1 | 1 | – |
    | 25 | box half-size x (its own axes) | 0 | 10 | m |
    | 26 | box half-size y | 0 | 10 | m |
    | 27 | box half-size z | 0 | 10 | m |

    ## Rewards

    reward = `reward_distance` + `reward_ctrl`:

    - `reward_distance` = -‖p_ee - goal‖ [m];
    - `reward_ctrl` = -c ‖q* - q‖² [rad²] (q* the servo targets), c = `ctrl_cost_weight`.

    `info` of a step: `reward_distance`, `reward_ctrl`, `V` (minimum signed distance from the
    links' capsules to the box [m] after the step), `cost` (1.0 if V < 0 after any physics step of
    this env step, else 0.0) and `violation_steps` (how many of its physics steps ended with
    V < 0); of a reset: `V` and `cost`.

    ## Starting State

    A plain reset draws the box (centre 0.35-0.65 m from the base's axis in front of the arm,
    0.15-0.8 m high, any yaw), then q in the middle 70 % of each joint range (`reset_fraction`)
    and q̇ in ±0.1 rad/s (`reset_speed`) until every link keeps 0.05 m from the box,
    non-adjacent links (and the pedestal) 0.01 m from each other and the end effector stays
    above 0.05 m, then a goal beyond the box as seen from the start end effector. `options` may
    set `obstacle_pos` (3,) [m], `obstacle_yaw` [rad], `qpos` (7,) [rad], `qvel` (7,) [rad/s]
    and `goal` (3,) [m]. The servos' targets start at q. All of it is deterministic given the
    seed.

    ## Episode End

    ### Termination

    The episode never terminates (reaching the goal or entering the box ends nothing).

    ### Truncation

    `max_episode_steps=100` env steps (registered, both ids): 2 s at the default 20 ms control
    period (frame_skip 10 × 2 ms).

    ## Arguments

    E.g. `gymnasium.make("mjcbf/Arm7-v0", frame_skip=5)`.

    Args:
        frame_skip: Physics steps (2 ms each) per control period.
        ctrl_cost_weight: c of the control cost.
        reset_fraction: A plain reset draws each joint in this middle fraction of its range,
            in [0, 1].
        reset_speed: A plain reset draws each q̇ in ±reset_speed [rad/s].
        render_mode: None, "human", "rgb_array" or "depth_array".
        width: Width of rendered images [px].
        height: Height of rendered images [px].
        camera_name: The camera of rendered images.
        normalized_actions: ctrl in [-1, 1]⁷ through affine servos (`mjcbf/Arm7Reach-v0`)
            instead of the targets themselves.

    ## Version History

    * `mjcbf/Arm7Reach-v0`: `mjcbf/Arm7-v0` with `normalized_actions=True` (ctrl in [-1, 1]).
    * `mjcbf/Arm7-v0`: the initial version.
    """

    metadata: dict[str, Any] = {  # noqa: RUF012  (Gymnasium's convention)
        "render_modes": ["human", "rgb_array", "depth_array"],
        "render_fps": 50,
    }

    def __init__(
        self,
        frame_skip: int = 10,
        ctrl_cost_weight: float = 1e-2,
        reset_fraction: float = _RESET_FRACTION,
        reset_speed: float = _RESET_SPEED,
        render_mode: str | None = None,
        width: int = _DEFAULT_SIZE[0],
        height: int = _DEFAULT_SIZE[1],
        camera_name: str | None = "overview",
        normalized_actions: bool = False,
    ) -> None:
        if int(frame_skip) != frame_skip or frame_skip < 1:
            raise InvalidParameterError(f"frame_skip must be an integer >= 1, got {frame_skip!r}")
        if not np.isfinite(ctrl_cost_weight) or ctrl_cost_weight < 0:
            raise InvalidParameterError(
                f"ctrl_cost_weight must be a finite number >= 0, got {ctrl_cost_weight!r}"
            )
        if not 0.0 <= reset_fraction <= 1.0:
            raise InvalidParameterError(
                f"reset_fraction must be a number in [0, 1], got {reset_fraction!r}"
            )
        if not 0.0 <= reset_speed <= _MAX_SPEED:
            raise InvalidParameterError(
                f"reset_speed must be a number in [0, {_MAX_SPEED:g}] [rad/s], got {reset_speed!r}"
            )
        self.ctrl_cost_weight = float(ctrl_cost_weight)
        self.reset_fraction = float(reset_fraction)
        self.reset_speed = float(reset_speed)
        self.normalized_actions = bool(normalized_actions)
        self._options: dict[str, Any] = {}
        self._violation_steps = 0  # physics steps with V < 0 in the current env step
        self._goal = np.zeros(3)
        self._obstacle_yaw = 0.0
        self.metadata = {
            **type(self).metadata,
            "render_fps": round(1.0 / (_TIMESTEP * frame_skip)),
        }
        asset = resources.files("mjcbf.assets").joinpath("arm7.xml")
        # The observation space needs the model: it is set right after MujocoEnv loads it.
        MujocoEnv.__init__(
            self,
            str(asset),
            int(frame_skip),
            observation_space=None,
            render_mode=render_mode,
            width=width,
            height=height,
            camera_name=camera_name,
        )
        self.observation_space = self._observation_space()
        self._site_id = self.model.site("end_effector").id
        self._obstacle_mocap = int(self.model.body("obstacle_body").mocapid[0])
        self._goal_mocap = int(self.model.body("goal_body").mocapid[0])
        self._obstacle_id = self.model.geom(_OBSTACLE_GEOM).id
        self._robot_ids = tuple(self.model.geom(name).id for name in _ROBOT_GEOMS)
        # non-adjacent pairs: links two or more apart, and the pedestal with link2 .. link7
        chain = (self.model.geom(_BASE_GEOM).id, *self._robot_ids)
        self._self_pairs = tuple(
            (chain[i], chain[j]) for i in range(len(chain)) for j in range(i + 2, len(chain))
        )
        self._half_sizes = self.model.geom_size[self._obstacle_id].copy()
        self._qpos_low, self._qpos_high = self.model.jnt_range.copy().T
        self._scratch = mujoco.MjData(self.model)  # for reaching_pose: leaves self.data alone
        self._monitor = SafetyMonitor(self.model, [Geom(_OBSTACLE_GEOM)], robot=list(_ROBOT_GEOMS))

    def _observation_space(self) -> spaces.Box:
        low_q, high_q = self.model.jnt_range.T
        coord = [_MAX_COORD] * 3
        high = np.concatenate(
            [high_q + _QPOS_SLACK, [_MAX_SPEED] * _NJ, coord, coord, coord, [1.0, 1.0], coord]
        )
        low = np.concatenate(
            [low_q - _QPOS_SLACK, [-_MAX_SPEED] * _NJ, [-_MAX_COORD] * 9, [-1.0, -1.0], [0.0] * 3]
        )
        return spaces.Box(low, high, shape=(_OBS_DIM,), dtype=np.float64)

    # --- MujocoEnv hooks -------------------------------------------------------------------
    def _initialize_simulation(self) -> tuple[mujoco.MjModel, mujoco.MjData]:
        model, data = super()._initialize_simulation()
        low, high = model.actuator_ctrlrange.copy().T
        # q* = offset + scale · ctrl: the identity unless normalized_actions
        self._target_offset, self._target_scale = np.zeros(model.nu), np.ones(model.nu)
        if self.normalized_actions:
            self._target_offset, self._target_scale = 0.5 * (low + high), 0.5 * (high - low)
            kp = model.actuator_gainprm[:, 0].copy()
            model.actuator_gainprm[:, 0] = kp * self._target_scale
            model.actuator_biasprm[:, 0] = kp * self._target_offset
            model.actuator_ctrlrange[:] = (-1.0, 1.0)
        return model, data

    def _set_action_space(self) -> spaces.Box:
        # float32 bounds rounded inwards: every action is a ctrl inside ctrlrange
        low, high = self.model.actuator_ctrlrange.T
        low32, high32 = low.astype(np.float32), high.astype(np.float32)
        low32 = np.where(low32 < low, np.nextafter(low32, np.float32(np.inf)), low32)
        high32 = np.where(high32 > high, np.nextafter(high32, np.float32(-np.inf)), high32)
        self.action_space = spaces.Box(low=low32, high=high32, dtype=np.float32)
        return self.action_space

    # --- quantities -----------------------------------------------------------------------
    @property
    def robot_geoms(self) -> tuple[str, ...]:
        """The names of the links' collision capsules, link1_geom .. link7_geom."""
        return _ROBOT_GEOMS

    @property
    def obstacle_geom(self) -> str:
        """The name of the box geom (the keep-out region)."""
        return _OBSTACLE_GEOM

    @property
    def goal(self) -> Array:
        """The goal point of the reward [m]. Shape (3,)."""
        return self._goal.copy()

    @property
    def obstacle_center(self) -> Array:
        """The box centre [m]. Shape (3,)."""
        return self.data.mocap_pos[self._obstacle_mocap].copy()

    @property
    def obstacle_yaw(self) -> float:
        """The box's rotation about the world z axis [rad]."""
        return self._obstacle_yaw

    @property
    def obstacle_half_sizes(self) -> Array:
        """The box half-sizes along its own axes [m]. Shape (3,)."""
        return self._half_sizes.copy()

    def servo_target(self, ctrl: Array) -> Array:
        """The servos' position targets q* [rad] for ``ctrl``: ctrl itself, or c + s·ctrl with
        ``normalized_actions``. Shape (7,)."""
        return np.asarray(self._target_offset + self._target_scale * np.asarray(ctrl))

    def end_effector(self) -> Array:
        """End-effector position from the current qpos [m]. Shape (3,)."""
        mujoco.mj_kinematics(self.model, self.data)
        return self.data.site_xpos[self._site_id].copy()

    def surface_distance(self) -> float:
        """V: the minimum signed distance from any link capsule to the box, recomputed from qpos by
        forward kinematics [m] (negative: penetration depth), by the same ground truth as the
        wrapper's (``mjcbf.safety.monitor.SafetyMonitor``)."""
        return self._monitor.distance(self.data)

    def _self_distance(self) -> float:
        m, d = self.model, self.data
        return min(mujoco.mj_geomDistance(m, d, a, b, _DISTMAX, None) for a, b in self._self_pairs)

    def reaching_pose(self, point: Array, q_init: Array | None = None) -> Array:
        """Joint angles within the joint ranges that put the end effector at ``point`` [m], or as
        close as damped least squares from ``q_init`` (default: the current q) gets [rad].

        Shape (7,). A position target that drives the arm there, e.g. into the box for an
        adversarial policy; ``self.data`` is not touched.
        """
        target = np.asarray(point, dtype=np.float64)
        if target.shape != (3,) or not np.all(np.isfinite(target)):
            raise InvalidParameterError(f"point must be 3 finite numbers [m], got {point!r}")
        m, d = self.model, self._scratch
        d.qpos[:] = self.data.qpos if q_init is None else q_init
        jac = np.zeros((3, m.nv))
        damping = _IK_DAMPING**2 * np.eye(3)
        for _ in range(_IK_ITERATIONS):
            mujoco.mj_kinematics(m, d)
            error = target - d.site_xpos[self._site_id]
            if np.linalg.norm(error) < _IK_TOLERANCE:
                break
            mujoco.mj_comPos(m, d)
            mujoco.mj_jacSite(m, d, jac, None, self._site_id)
            step = jac.T @ np.linalg.solve(jac @ jac.T + damping, error)
            d.qpos[:] = np.clip(d.qpos + step, self._qpos_low, self._qpos_high)
        return d.qpos.copy()

    def _get_obs(self) -> Array:
        yaw = self._obstacle_yaw
        return np.concatenate(
            [
                self.data.qpos,
                self.data.qvel,
                self.end_effector(),
                self._goal,
                self.data.mocap_pos[self._obstacle_mocap],
                [np.cos(yaw), np.sin(yaw)],
                self._half_sizes,
            ]
        )

    # --- Gymnasium API ----------------------------------------------------------------------
    def _reward_terms(self) -> dict[str, float]:
        """The terms of the reward after a step, each reported in ``info``; the reward is their
        sum: distance -‖p_ee - goal‖ [m] and control cost -c ‖q* - q‖² [rad²]."""
        distance = float(np.linalg.norm(self.end_effector() - self._goal))
        ctrl = float(np.sum(np.square(self.servo_target(self.data.ctrl) - self.data.qpos)))
        return {"reward_distance": -distance, "reward_ctrl": -self.ctrl_cost_weight * ctrl}

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Array, dict[str, Any]]:
        options = dict(options or {})
        unknown = sorted(str(key) for key in options if key not in _OPTION_KEYS)
        if unknown:
            raise UnknownNameError(
                f"unknown reset option(s) {', '.join(map(repr, unknown))}; "
                f"valid options: {', '.join(_OPTION_KEYS)}"
            )
        self._options = self._check_options(options)
        return super().reset(seed=seed, options=options)

    def reset_model(self) -> Array:
        opts = self._options
        centre = opts.get("obstacle_pos")
        yaw = opts.get("obstacle_yaw")
        self._place_obstacle(
            self._sample_obstacle_centre() if centre is None else centre,
            float(self.np_random.uniform(-np.pi, np.pi)) if yaw is None else float(yaw),
        )
        qpos, qvel, goal = opts.get("qpos"), opts.get("qvel"), opts.get("goal")
        if qpos is None:
            self._sample_start(qvel, goal)
        else:
            self.data.qpos[:] = qpos
            self.data.qvel[:] = self._sample_qvel() if qvel is None else qvel
            mujoco.mj_kinematics(self.model, self.data)
            sampled = self._sample_goal() if goal is None else goal
            if sampled is None:
                raise InvalidParameterError(
                    "could not sample a goal beyond the box for the start in options['qpos'] "
                    f"(end effector {self.data.site_xpos[self._site_id].tolist()}); "
                    "pass options['goal'] as well"
                )
            self._goal = sampled
        self.data.ctrl[:] = (self.data.qpos - self._target_offset) / self._target_scale  # q* = q
        self.data.mocap_pos[self._goal_mocap] = self._goal
        mujoco.mj_forward(self.model, self.data)
        return self._get_obs()

    # --- helpers --------------------------------------------------------------------------
    def _check_options(self, options: dict[str, Any]) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for key in ("obstacle_pos", "goal"):
            value = _vector_option(options, key, 3)
            if value is not None and np.any(np.abs(value) > _MAX_COORD):
                raise InvalidParameterError(
                    f"options[{key!r}] must lie within ±{_MAX_COORD:g} m on each axis, "
                    f"got {value.tolist()}"
                )
            out[key] = value
        if "obstacle_yaw" in options:
            yaw = options["obstacle_yaw"]
            if isinstance(yaw, bool) or not isinstance(yaw, (int, float, np.number)):
                raise InvalidParameterError(
                    f"options['obstacle_yaw'] must be a finite number [rad], got {yaw!r}"
                )
            if not np.isfinite(yaw):
                raise InvalidParameterError(
                    f"options['obstacle_yaw'] must be a finite number [rad], got {yaw!r}"
                )
            out["obstacle_yaw"] = float(yaw)
        qpos = _vector_option(options, "qpos", _NJ)
        if qpos is not None:
            low, high = self.model.jnt_range.T
            if np.any(qpos < low) or np.any(qpos > high):
                raise InvalidParameterError(
                    "options['qpos'] must lie within the joint ranges "
                    f"{self.model.jnt_range.tolist()} [rad], got {qpos.tolist()}"
                )
        out["qpos"] = qpos
        qvel = _vector_option(options, "qvel", _NJ)
        if qvel is not None and np.any(np.abs(qvel) > _MAX_SPEED):
            raise InvalidParameterError(
                f"options['qvel'] must lie within ±{_MAX_SPEED:g} rad/s, got {qvel.tolist()}"
            )
        out["qvel"] = qvel
        return {key: value for key, value in out.items() if value is not None}

    def _sample_obstacle_centre(self) -> Array:
        radius = self.np_random.uniform(*_OBSTACLE_RADIUS)
        azimuth = self.np_random.uniform(-_OBSTACLE_AZIMUTH, _OBSTACLE_AZIMUTH)
        height = self.np_random.uniform(*_OBSTACLE_HEIGHT)
        return np.array([radius * np.cos(azimuth), radius * np.sin(azimuth), height])

    def _place_obstacle(self, centre: Array, yaw: float) -> None:
        self._obstacle_yaw = yaw
        self.data.mocap_pos[self._obstacle_mocap] = centre
        self.data.mocap_quat[self._obstacle_mocap] = _quat_z(yaw)

    def _sample_qvel(self) -> Array:
        return self.np_random.uniform(-self.reset_speed, self.reset_speed, size=_NJ)

    def _sample_start(self, qvel: Array | None, goal: Array | None) -> None:
        mid = 0.5 * (self._qpos_low + self._qpos_high)
        half = 0.5 * self.reset_fraction * (self._qpos_high - self._qpos_low)
        for _ in range(_MAX_RESET_TRIES):
            self.data.qpos[:] = mid + half * self.np_random.uniform(-1.0, 1.0, size=_NJ)
            self.data.qvel[:] = self._sample_qvel() if qvel is None else qvel
            mujoco.mj_kinematics(self.model, self.data)
            if (
                self.data.site_xpos[self._site_id, 2] < _MIN_EE_HEIGHT
                or self.surface_distance() < _OBSTACLE_MARGIN
                or self._self_distance() < _SELF_MARGIN
            ):
                continue
            sampled = self._sample_goal() if goal is None else goal
            if sampled is not None:
                self._goal = sampled
                return
        raise InvalidParameterError(
            f"could not sample a start within {_MAX_RESET_TRIES} tries that keeps "
            f"{_OBSTACLE_MARGIN} m from the box (centre {self.obstacle_center.tolist()}, yaw "
            f"{self._obstacle_yaw}); move the box (options['obstacle_pos']) or pass options['qpos']"
        )

    def _sample_goal(self) -> Array | None:
        """A goal beyond the box centre on the line from the current end effector through it,
        inside the reach and outside the box; None if ``_GOAL_TRIES`` draws all fail."""
        start = self.data.site_xpos[self._site_id]
        centre = self.data.mocap_pos[self._obstacle_mocap]
        to_box = centre - start
        direction = to_box / max(float(np.linalg.norm(to_box)), 1e-9)
        rot = _rot_z(self._obstacle_yaw)
        for _ in range(_GOAL_TRIES):
            beyond = self.np_random.uniform(*_GOAL_BEYOND)
            jitter = self.np_random.uniform(-_GOAL_JITTER, _GOAL_JITTER, size=3)
            goal = centre + beyond * direction + jitter
            outside = np.maximum(np.abs(rot.T @ (goal - centre)) - self._half_sizes, 0.0)
            if (
                np.linalg.norm(goal - _SHOULDER) <= _GOAL_REACH
                and goal[2] >= _GOAL_MIN_HEIGHT
                and np.hypot(goal[0], goal[1]) >= _GOAL_MIN_RADIUS
                and np.linalg.norm(outside) >= _GOAL_BOX_MARGIN
            ):
                return np.asarray(goal, dtype=np.float64)
        return None
