"""mjcbf: Control Barrier Function safety filters for robots simulated in MuJoCo.

``import mjcbf`` registers ``mjcbf/TwoLinkArm-v0``, ``mjcbf/TwoLinkArmReach-v0`` and ``-v1``,
``mjcbf/Arm7-v0`` and ``mjcbf/Arm7Reach-v0``, and does nothing else: it imports neither
``mujoco`` nor :mod:`mjcbf.viz` and leaves ``MUJOCO_GL`` alone. The filter, the wrappers and the
obstacles (``mjcbf.CBFFilter``, ...) load from :mod:`mjcbf.safety` at their first use.

Rendering headless: set ``MUJOCO_GL=egl`` (or ``osmesa``) before ``mujoco`` is imported. The
``mjcbf`` command line chooses it itself (:mod:`mjcbf.viz.gl`); in a process that imported
``mujoco`` without it, the first render of mjcbf's envs and videos switches MuJoCo to the
headless backend when it can, else raises :class:`RenderingUnavailableError` with the fix.
"""

from __future__ import annotations

import importlib
from importlib.metadata import PackageNotFoundError, version
from typing import TYPE_CHECKING, Any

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

if TYPE_CHECKING:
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

try:
    __version__ = version("mjcbf")
except PackageNotFoundError:  # a source tree that is not installed
    __version__ = "0+unknown"

_SAFETY = (
    "CBFFilter",
    "FilterResult",
    "Geom",
    "HalfSpace",
    "PDController",
    "SafeActionWrapper",
    "Sphere",
    "Subtree",
    "VectorSafeActionWrapper",
)
"""Names of :mod:`mjcbf.safety` that ``mjcbf`` exports, imported at their first use."""


def __getattr__(name: str) -> Any:
    if name not in _SAFETY:
        raise AttributeError(f"module 'mjcbf' has no attribute {name!r}")
    value = getattr(importlib.import_module("mjcbf.safety"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_SAFETY})


ENV_ID = "mjcbf/TwoLinkArm-v0"
MAX_EPISODE_STEPS = 60_000  # the paper's 60 s at the default 1 ms control period
REACH_ENV_ID = "mjcbf/TwoLinkArmReach-v0"
REACH_EPISODE_STEPS = 250  # 2.5 s at its 10 ms control period (mjcbf.envs.reach.EPISODE_STEPS)
REACH_V1_ENV_ID = "mjcbf/TwoLinkArmReach-v1"  # the obstacle drawn at every reset
ARM7_ENV_ID = "mjcbf/Arm7-v0"
ARM7_EPISODE_STEPS = 100  # 2 s at its 20 ms control period (mjcbf.envs.arm7.EPISODE_STEPS)
ARM7_REACH_ENV_ID = "mjcbf/Arm7Reach-v0"  # Arm7-v0 with ctrl in [-1, 1] for RL

# (id, entry point, max_episode_steps, kwargs)
_ENVS: tuple[tuple[str, str, int, dict[str, bool]], ...] = (
    (ENV_ID, "mjcbf.envs.two_link_arm:TwoLinkArmEnv", MAX_EPISODE_STEPS, {}),
    (REACH_ENV_ID, "mjcbf.envs.reach:TwoLinkArmReachEnv", REACH_EPISODE_STEPS, {}),
    (
        REACH_V1_ENV_ID,
        "mjcbf.envs.reach:TwoLinkArmReachEnv",
        REACH_EPISODE_STEPS,
        {"randomize_obstacle": True},
    ),
    (ARM7_ENV_ID, "mjcbf.envs.arm7:Arm7Env", ARM7_EPISODE_STEPS, {}),
    (
        ARM7_REACH_ENV_ID,
        "mjcbf.envs.arm7:Arm7Env",
        ARM7_EPISODE_STEPS,
        {"normalized_actions": True},
    ),
)
for _id, _entry_point, _steps, _kwargs in _ENVS:
    if _id not in registry:
        register(id=_id, entry_point=_entry_point, max_episode_steps=_steps, kwargs=_kwargs)

__all__ = [
    "ARM7_ENV_ID",
    "ARM7_REACH_ENV_ID",
    "ENV_ID",
    "REACH_ENV_ID",
    "REACH_V1_ENV_ID",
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
