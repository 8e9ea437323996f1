"""mjcbf: Control Barrier Function safety filters for robots simulated in MuJoCo.

``import mjcbf`` registers ``mjcbf/TwoLinkArm-v0``, ``mjcbf/TwoLinkArmReach-v0`` and
``mjcbf/Arm7-v0``. It first
chooses the headless OpenGL backend (``MUJOCO_GL``: the user's, else EGL, else OSMesa), which
MuJoCo reads at its import.
"""
# ruff: noqa: I001  (the GL choice must be imported before anything imports mujoco)

import mjcbf.viz.gl  # noqa: F401

from gymnasium.envs.registration import register, registry

from mjcbf.errors import (
    ConcurrentUseError,
    FrozenAttributeError,
    InvalidActionError,
    InvalidParameterError,
    InvalidTypeError,
    MjcbfError,
    RenderingUnavailableError,
    UnknownNameError,
    UnsupportedModelError,
)
from mjcbf.safety import (
    CBFFilter,
    FilterResult,
    Geom,
    HalfSpace,
    PDController,
    SafeActionWrapper,
    Sphere,
    Subtree,
    VectorSafeActionWrapper,
)

__version__ = "0.1.0"

ENV_ID = "mjcbf/TwoLinkArm-v0"
MAX_EPISODE_STEPS = 60_000  # the paper's 60 s at the default 1 ms control period
REACH_ENV_ID = "mjcbf/TwoLinkArmReach-v0"
REACH_EPISODE_STEPS = 250  # 2.5 s at its 10 ms control period (mjcbf.envs.reach.EPISODE_STEPS)
ARM7_ENV_ID = "mjcbf/Arm7-v0"
ARM7_EPISODE_STEPS = 100  # 2 s at its 20 ms control period (mjcbf.envs.arm7.EPISODE_STEPS)

if ENV_ID not in registry:
    register(
        id=ENV_ID,
        entry_point="mjcbf.envs.two_link_arm:TwoLinkArmEnv",
        max_episode_steps=MAX_EPISODE_STEPS,
    )
if REACH_ENV_ID not in registry:
    register(
        id=REACH_ENV_ID,
        entry_point="mjcbf.envs.reach:TwoLinkArmReachEnv",
        max_episode_steps=REACH_EPISODE_STEPS,
    )

if ARM7_ENV_ID not in registry:
    register(
        id=ARM7_ENV_ID,
        entry_point="mjcbf.envs.arm7:Arm7Env",
        max_episode_steps=ARM7_EPISODE_STEPS,
    )

__all__ = [
    "ARM7_ENV_ID",
    "ENV_ID",
    "REACH_ENV_ID",
    "CBFFilter",
    "ConcurrentUseError",
    "FilterResult",
    "FrozenAttributeError",
    "Geom",
    "HalfSpace",
    "InvalidActionError",
    "InvalidParameterError",
    "InvalidTypeError",
    "MjcbfError",
    "PDController",
    "RenderingUnavailableError",
    "SafeActionWrapper",
    "Sphere",
    "Subtree",
    "UnknownNameError",
    "UnsupportedModelError",
    "VectorSafeActionWrapper",
]
