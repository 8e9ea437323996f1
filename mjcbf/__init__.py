"""mjcbf: Control Barrier Function safety filters for robots simulated in MuJoCo.

``import mjcbf`` registers ``mjcbf/TwoLinkArm-v0``. It first chooses the headless OpenGL
backend (``MUJOCO_GL``: the user's, else EGL, else OSMesa), which MuJoCo reads at its import.
"""
# ruff: noqa: I001  (the GL choice must be imported before anything imports mujoco)

import mjcbf.viz.gl  # noqa: F401

from gymnasium.envs.registration import register, registry

from mjcbf.errors import (
    InvalidActionError,
    InvalidParameterError,
    MjcbfError,
    RenderingUnavailableError,
    UnknownNameError,
    UnsupportedModelError,
)
from mjcbf.safety import (
    CBFFilter,
    FilterResult,
    HalfSpace,
    PDController,
    SafeActionWrapper,
    Sphere,
)

__version__ = "0.1.0"

ENV_ID = "mjcbf/TwoLinkArm-v0"
MAX_EPISODE_STEPS = 60_000  # the paper's 60 s at the default 1 ms control period

if ENV_ID not in registry:
    register(
        id=ENV_ID,
        entry_point="mjcbf.envs.two_link_arm:TwoLinkArmEnv",
        max_episode_steps=MAX_EPISODE_STEPS,
    )

__all__ = [
    "ENV_ID",
    "CBFFilter",
    "FilterResult",
    "HalfSpace",
    "InvalidActionError",
    "InvalidParameterError",
    "MjcbfError",
    "PDController",
    "RenderingUnavailableError",
    "SafeActionWrapper",
    "Sphere",
    "UnknownNameError",
    "UnsupportedModelError",
]
