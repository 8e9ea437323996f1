"""The CBF: dynamics from MuJoCo, barriers, the QP filter, controllers, the wrappers."""

from mjcbf.safety.barriers import BarrierRow, HalfSpace, Sphere
from mjcbf.safety.controllers import PDController
from mjcbf.safety.dynamics import PointDynamics, PointState
from mjcbf.safety.filter import CBFFilter, FilterResult
from mjcbf.safety.geometry import Geom, Subtree
from mjcbf.safety.monitor import SafetyMonitor
from mjcbf.safety.vector import VectorSafeActionWrapper
from mjcbf.safety.wrapper import SafeActionWrapper

__all__ = [
    "BarrierRow",
    "CBFFilter",
    "FilterResult",
    "Geom",
    "HalfSpace",
    "PDController",
    "PointDynamics",
    "PointState",
    "SafeActionWrapper",
    "SafetyMonitor",
    "Sphere",
    "Subtree",
    "VectorSafeActionWrapper",
]
