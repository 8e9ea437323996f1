"""The checks of every filter call that are not about safety: whose data it is, which thread.

A filter owns scratch data (``MjData`` copies for the one-period prediction and the braking
rollout, the solver's workspace) and the state of its last answer. So:

- it answers for its own model only: ``data`` of another model (another robot, or the same one
  compiled again with other parameters) is refused. The model is compared by identity, which
  costs one pointer comparison; a model equal in every quantity the filter reads (the copy in a
  pickled or deep-copied env) is accepted once and then known by identity too;
- one call at a time: a call that starts while another thread is inside the same filter raises
  ``ConcurrentUseError`` instead of sharing the scratch (which gave wrong answers and crashes).
  Calls from different threads one after the other are fine. Give each thread its own filter
  (the vector wrappers build one per sub-env);
- what it is built from stays as built: assigning ``tau_d``, ``alpha``, ``bounds`` or
  ``obstacles`` raises ``FrozenAttributeError`` (``Frozen``), since its conditions, kernels and
  scratch keep what they were built with and would silently disagree with the new value.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Generic, TypeVar, cast, overload

import mujoco
import numpy as np

from mjcbf.errors import ConcurrentUseError, FrozenAttributeError, InvalidParameterError
from mjcbf.validate import require

T = TypeVar("T")

_SIZES = ("nq", "nv", "nu", "na", "nbody", "njnt", "ngeom", "nsite", "nmocap", "neq", "nsensor")
_OPTIONS = ("timestep", "integrator", "disableflags", "enableflags", "density", "viscosity")
_ARRAYS = (
    "body_parentid",
    "body_mass",
    "body_pos",
    "body_quat",
    "body_ipos",
    "body_iquat",
    "body_inertia",
    "jnt_type",
    "jnt_axis",
    "jnt_range",
    "jnt_limited",
    "jnt_stiffness",
    "qpos0",
    "qpos_spring",
    "dof_damping",
    "dof_armature",
    "dof_frictionloss",
    "geom_type",
    "geom_size",
    "geom_pos",
    "geom_quat",
    "site_pos",
    "actuator_trntype",
    "actuator_trnid",
    "actuator_gear",
    "actuator_gainprm",
    "actuator_biasprm",
    "actuator_ctrlrange",
    "actuator_ctrllimited",
    "actuator_forcerange",
    "actuator_forcelimited",
    "actuator_gaintype",
    "actuator_biastype",
    "actuator_dyntype",
    "body_gravcomp",
    "eq_type",
    "eq_data",
    "eq_active0",
)


def same_model(a: mujoco.MjModel, b: mujoco.MjModel) -> bool:
    """Whether two models agree in every size and quantity the filter reads (kinematics,
    inertia, geoms, actuators, options): the same robot, e.g. a pickled copy."""
    if a is b:
        return True
    if any(getattr(a, s) != getattr(b, s) for s in _SIZES):
        return False
    if any(getattr(a.opt, k) != getattr(b.opt, k) for k in _OPTIONS):
        return False
    if not np.array_equal(a.opt.gravity, b.opt.gravity):
        return False
    return all(np.array_equal(getattr(a, k), getattr(b, k)) for k in _ARRAYS)


class ModelCheck:
    """Refuses ``MjData`` of another model (``InvalidParameterError``) and non-``MjData``
    (``InvalidTypeError``, by ``validate.require``); the filter's model by identity, an equal
    copy once compared."""

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        self._copy = model  # an equal model met before (a pickled copy), else the model

    def __call__(self, data: mujoco.MjData) -> None:
        model = getattr(data, "model", None)
        if model is self.model or model is self._copy:
            return
        require("data", data, mujoco.MjData, "the mujoco.MjData of the filter's model")
        model = data.model
        if not same_model(self.model, model):
            raise InvalidParameterError(
                "data belongs to another model than the filter's (its sizes or parameters "
                f"differ: nq {model.nq} vs {self.model.nq}, nv {model.nv} vs {self.model.nv}, "
                f"nu {model.nu} vs {self.model.nu}, ngeom {model.ngeom} vs {self.model.ngeom}); "
                "build a filter for that model"
            )
        self._copy = model

    def adopt(self, data: mujoco.MjData) -> None:
        """Accept ``data`` from now on: its ``model`` is MuJoCo's pickled snapshot of the model,
        and the env steps it with the filter's (the wrapper vouches for it after unpickling)."""
        self._copy = data.model

    def __getstate__(self) -> dict[str, object]:
        return {"model": self.model, "_copy": self.model}


class OneCallAtATime:
    """A non-blocking lock, used as ``with busy:`` or, on the hot path, as ``busy.acquire()``
    then ``busy.release()`` in a ``try``/``finally`` (no Python-level ``__exit__``): entering
    raises ``ConcurrentUseError`` while another thread is inside; pickles and deep-copies as a
    fresh, free lock."""

    __slots__ = ("_lock", "release")

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.release = self._lock.release  # the lock's own: one C call

    def __reduce__(self) -> tuple[type[OneCallAtATime], tuple[()]]:
        return (OneCallAtATime, ())

    def acquire(self) -> None:
        if not self._lock.acquire(blocking=False):
            raise ConcurrentUseError(
                "this CBFFilter is in use by another thread: a filter keeps scratch data and "
                "its last answer, so it serves one call at a time; give each thread (each "
                "worker, each env) a filter of its own"
            )

    def __enter__(self) -> None:
        self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


class Frozen(Generic[T]):
    """A read-only attribute fixed at construction, stored under ``_<name>``: reading gives it
    (through ``expose``, if given: e.g. read-only views of arrays the owner keeps writable),
    assigning or deleting raises ``FrozenAttributeError`` with ``advice`` (what to do instead).
    Document the attribute with a string right after its assignment (an attribute docstring)."""

    def __init__(self, advice: str, expose: Callable[[T], T] | None = None) -> None:
        self.advice, self.expose = advice, expose
        self.name = self.private = ""

    def __set_name__(self, owner: type, name: str) -> None:
        self.name, self.private = f"{owner.__name__}.{name}", f"_{name}"

    @overload
    def __get__(self, obj: None, owner: type | None = None) -> Frozen[T]: ...
    @overload
    def __get__(self, obj: object, owner: type | None = None) -> T: ...
    def __get__(self, obj: object, owner: type | None = None) -> T | Frozen[T]:
        if obj is None:
            return self
        value = cast(T, getattr(obj, self.private))
        return value if self.expose is None else self.expose(value)

    def __set__(self, obj: object, value: object) -> None:
        raise FrozenAttributeError(f"{self.name} is fixed at construction: {self.advice}")

    def __delete__(self, obj: object) -> None:
        self.__set__(obj, None)
