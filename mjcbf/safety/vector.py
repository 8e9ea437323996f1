"""``VectorSafeActionWrapper``: the CBF filter on a whole batch of a ``SyncVectorEnv`` at once.

Two ways to filter vectorized MuJoCo envs:

- per sub-env, in any vector env: ``gym.make_vec(id, n, vectorization_mode="sync" | "async",
  wrappers=[functools.partial(mjcbf.SafeActionWrapper, obstacles=...)])``; each sub-env (in its
  own process for "async") filters its own action. ``functools.partial`` of the class pickles
  with plain ``pickle`` (a lambda needs cloudpickle, which Gymnasium and SB3 use anyway);
- on the batch, for a ``SyncVectorEnv``: ``VectorSafeActionWrapper(gym.make_vec(id, n,
  vectorization_mode="sync"), obstacles)``, which holds one :class:`SafeActionWrapper` per
  sub-env (``vec.envs[i]``) and uses its ``filter_action``, ``start_step`` and ``step_info``.

Both give the same actions and the same ``info`` (tests/test_vector.py). A live wrapper pickles
too, with cloudpickle (``make_vec`` keeps its env factories as closures, which plain pickle
refuses); the copy steps exactly like the original.
"""

from __future__ import annotations

import inspect
from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium.utils import RecordConstructorArgs
from gymnasium.vector import AutoresetMode, SyncVectorEnv, VectorActionWrapper, VectorEnv
from numpy.typing import NDArray

from mjcbf.errors import InvalidActionError, InvalidTypeError
from mjcbf.safety.barriers import Obstacle
from mjcbf.safety.wrapper import SafeActionWrapper

Array = NDArray[np.float64]
# the keyword arguments a VectorSafeActionWrapper hands to each sub-env's SafeActionWrapper
_WRAPPER_KEYWORDS = tuple(inspect.signature(SafeActionWrapper.__init__).parameters)[3:]


class VectorSafeActionWrapper(VectorActionWrapper[Any, Any, Any, Any], RecordConstructorArgs):
    """Filter a batch of actions, one :class:`SafeActionWrapper` per sub-env of a SyncVectorEnv.

    ``step(actions)`` (shape (num_envs, nu)): each row is checked, clipped and filtered at its
    sub-env's state, then the vector env steps. ``info["cbf"]`` is the single-env wrapper's
    ``info["cbf"]`` batched the Gymnasium way (a dict of arrays, each with its ``_key`` mask, and
    ``info["_cbf"]``); ``info["cost"]`` (with ``info["_cost"]``) is 1.0 where V < 0 after any
    physics step of that sub-env's step.

    Autoreset (Gymnasium 1.x, the vector env's ``autoreset_mode``):

    - ``next_step`` (the default): a sub-env that ended on the previous step is reset on this
      one and its action is ignored. Its filter forgets its previous answer
      (``wrapper.cbf.reset()``), nothing is filtered, and it reports ``info["_cbf"][i] = False``
      and, for ``info["cost"][i]``, what its reset reported (``TwoLinkArmEnv``: 1.0 if it starts
      inside the obstacle), else 0.0 with ``info["_cost"][i] = False``. As in Gymnasium, a key
      that no sub-env has on a step (``cbf`` when every sub-env is being reset) is absent;
    - ``same_step``: a sub-env that ended is reset inside this step; its filter forgets its
      answer before the next step;
    - ``disabled``: ``reset(options={"reset_mask": mask})`` resets the masked sub-envs' filters.

    Args:
        env: A ``SyncVectorEnv`` (or a vector wrapper of one) of MuJoCo envs with Box actions.
        obstacles: Sphere/HalfSpace keep-out regions, the same for every sub-env.
        **kwargs: ``point``, ``time_headway``, ``alpha``, ``ctrl_bounds``, ``solver``,
            ``discretization``, ``shield``: as for :class:`SafeActionWrapper`.

    It records ``obstacles`` and ``kwargs`` as Gymnasium's vector wrappers do
    (``RecordConstructorArgs``); Gymnasium's vector wrappers pass the vector env's ``spec``
    through unchanged, so ``gymnasium.make_vec`` does not build this wrapper from a spec.

    Raises:
        TypeError: ``env`` is not a SyncVectorEnv (its sub-envs live in other processes: wrap
            each of them instead, with ``make_vec(id, n, vectorization_mode="async",
            wrappers=[functools.partial(SafeActionWrapper, obstacles=...)])``).
    """

    def __init__(
        self,
        env: VectorEnv[Any, Any, Any],
        obstacles: Sequence[Obstacle] | Obstacle,
        **kwargs: Any,
    ) -> None:
        base = getattr(env, "unwrapped", env)
        if not isinstance(base, SyncVectorEnv):
            raise InvalidTypeError(
                "VectorSafeActionWrapper needs a SyncVectorEnv (it filters in this process, "
                f"reading each sub-env's MjData), got {type(base).__name__}; for async or "
                "subprocess vector envs filter inside each sub-env instead: "
                'gym.make_vec(id, n, vectorization_mode="async", '
                "wrappers=[functools.partial(mjcbf.SafeActionWrapper, obstacles=...)])"
            )
        unknown = sorted(set(kwargs) - set(_WRAPPER_KEYWORDS))
        if unknown:
            raise InvalidTypeError(
                f"keyword arguments must be those of SafeActionWrapper "
                f"({', '.join(_WRAPPER_KEYWORDS)}), got {', '.join(map(repr, unknown))}"
            )
        VectorActionWrapper.__init__(self, env)
        self.wrappers = [SafeActionWrapper(sub, obstacles, **kwargs) for sub in base.envs]
        RecordConstructorArgs.__init__(self, obstacles=obstacles, **kwargs)  # as Gymnasium's
        self.autoreset_mode = AutoresetMode(base.autoreset_mode)
        self._resetting = np.zeros(self.num_envs, dtype=np.bool_)  # autoreset on the next step

    def check_actions(self, actions: Any) -> Array:
        """The batch as float64 of shape (num_envs, nu), else ``InvalidActionError``; each row
        is checked further (finite) by its sub-env's wrapper."""
        try:
            batch = np.asarray(actions, dtype=np.float64)
        except (TypeError, ValueError) as err:
            raise InvalidActionError(f"actions must be numeric, got {actions!r}") from err
        shape = (self.num_envs, *self.wrappers[0].action_space.shape)  # type: ignore[misc]
        if batch.shape != shape:
            raise InvalidActionError(f"actions must have shape {shape}, got shape {batch.shape}")
        return batch

    def actions(self, actions: Any) -> Array:
        """The filtered batch (shape (num_envs, nu)). A sub-env about to be autoreset keeps its
        (ignored) action, and its filter forgets its previous answer."""
        nominal = self.check_actions(actions)
        out = nominal.copy()
        for i, wrapper in enumerate(self.wrappers):
            if self._resetting[i]:
                wrapper.cbf.reset()
            else:
                out[i] = wrapper.filter_action(nominal[i])
        return out

    def step(
        self, actions: Any
    ) -> tuple[Any, NDArray[Any], NDArray[np.bool_], NDArray[np.bool_], dict[str, Any]]:
        nominal = self.check_actions(actions)
        stepped = np.flatnonzero(~self._resetting)
        for i in stepped:
            self.wrappers[i].start_step()
        obs, reward, terminated, truncated, infos = self.env.step(self.actions(nominal))
        ended = np.logical_or(terminated, truncated)
        for i in stepped:
            env_info = self._env_cost(infos, int(i), bool(ended[i]))
            infos = self._add_info(infos, self.wrappers[i].step_info(nominal[i], env_info), int(i))
        if self.autoreset_mode == AutoresetMode.NEXT_STEP:
            self._resetting = ended
        elif self.autoreset_mode == AutoresetMode.SAME_STEP:
            for i in np.flatnonzero(ended):
                self.wrappers[i].cbf.reset()
        return obs, reward, terminated, truncated, infos

    def _env_cost(self, infos: dict[str, Any], i: int, ended: bool) -> dict[str, Any] | None:
        """Sub-env i's own ``cost`` of this step (under same-step autoreset, an ended sub-env's
        is in ``final_info``: ``infos`` holds its reset's), or None where it reports none."""
        if ended and self.autoreset_mode == AutoresetMode.SAME_STEP:
            infos = infos.get("final_info", {})
        if "cost" not in infos or not infos.get("_cost", np.ones(self.num_envs, bool))[i]:
            return None
        return {"cost": infos["cost"][i]}

    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Reset the vector env (``options["reset_mask"]``: only those sub-envs) and the
        filters of the sub-envs it resets."""
        mask = (options or {}).get("reset_mask")  # read first: SyncVectorEnv pops it
        reset = np.ones(self.num_envs, dtype=np.bool_) if mask is None else np.asarray(mask)
        result = self.env.reset(seed=seed, options=options)  # type: ignore[arg-type]
        for i in np.flatnonzero(reset):
            self.wrappers[i].cbf.reset()
        self._resetting[reset] = False
        return result
