"""One episode, the loop of ``mjcbf simulate --env`` and of every violation suite: policy → filter
→ ``data.ctrl`` → the physics steps of the control period, the ground truth after each."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from mjcbf.errors import MjcbfError
from mjcbf.policies import Policy, action_box

if TYPE_CHECKING:
    from mjcbf.safety.filter import FilterResult
    from mjcbf.safety.wrapper import SafeActionWrapper

Array = NDArray[np.float64]


class FilterTally:
    """What a filter did over an episode, one :meth:`add` per control step: the steps where it
    acted, where it was infeasible and where the braking shield moved its answer, and the sum
    of its corrections ‖u − û‖."""

    def __init__(self) -> None:
        self.active = self.infeasible = self.shielded = 0
        self.correction = 0.0

    def add(self, result: FilterResult) -> None:
        """Count one ``FilterResult``."""
        self.active += int(result.active)
        self.infeasible += int(not result.feasible)
        self.shielded += int(result.shield is not None and result.shield.weight > 0.0)
        self.correction += float(result.correction)

    def record(self) -> dict[str, Any]:
        """The episode record's keys: active_steps, shield_steps, infeasible_steps and
        correction_sum."""
        return {
            "active_steps": self.active,
            "shield_steps": self.shielded,
            "infeasible_steps": self.infeasible,
            "correction_sum": self.correction,
        }


@dataclass
class Rollout:
    """One episode as :func:`simulate_episode` ran it (n_ctrl control steps of n_sub physics
    steps each).

    Attributes:
        measured: ``measure(data)`` after physics step j, the state at t₀ + (j+1)·dt.
            Shape (n_ctrl·n_sub, *shape of one measurement).
        u_nominal: The policy's û of each control step [ctrl units]. Shape (n_ctrl, nu).
        u: ``data.ctrl`` over each control period (held for its n_sub physics steps).
            Shape (n_ctrl, nu).
        active: The control steps where the filter changed û. Shape (n_ctrl,).
        filter_ns: Wall time of each filter call [ns]. Shape (n_ctrl,), (0,) unfiltered.
        tally: What the filter did (all zero unfiltered).
    """

    measured: Array
    u_nominal: Array
    u: Array
    active: NDArray[np.bool_]
    filter_ns: NDArray[np.int64]
    tally: FilterTally


def simulate_episode(
    env: Any,
    policy: Policy,
    measure: Callable[[mujoco.MjData], Any],
    n_ctrl: int,
    wrapper: SafeActionWrapper | None = None,
    *,
    clip: bool = False,
    failures: bool = False,
    after_filter: Callable[[int, FilterResult | None], None] | None = None,
    after_physics_step: Callable[[int, mujoco.MjData], None] | None = None,
    progress: str | None = None,
) -> Rollout:
    """Simulate ``n_ctrl`` control steps of the MuJoCo env ``env`` from its current state.

    Per control step k: ``mj_forward``; û = ``policy(k, data)``; with ``wrapper`` (on ``env``)
    u = ``wrapper.filter_action(û)``, timed with ``time.perf_counter_ns``, tallied and passed to
    ``after_filter(k, result)``; without it u = û (clipped to the action space if ``clip``);
    ``data.ctrl = u``; then ``env.frame_skip`` ``mj_step`` calls, each followed by
    ``measure(data)`` into row j of ``Rollout.measured`` and ``after_physics_step(j, data)``.

    ``measure`` is the ground truth: V (or whatever the caller checks) after EVERY physics step,
    recomputed from the state by MuJoCo's own geometry (``SafetyMonitor.distance``,
    ``mj_geomDistance``, ``mj_kinematics``), never taken from the filter's belief (its h̃ and V
    at the sample, in the ``FilterResult``).

    Args:
        failures: Count an ``MjcbfError`` of the filter as a failure, not an error: û clipped to
            the action space is applied, untallied, and ``after_filter`` gets None.
        progress: The label of a tqdm bar over the control steps; None: no bar.
    """
    model, data = env.model, env.data
    n_sub = int(getattr(env, "frame_skip", 1))
    lo, hi = action_box(env)
    u_nominal, u_applied = np.empty((n_ctrl, model.nu)), np.empty((n_ctrl, model.nu))
    active = np.zeros(n_ctrl, dtype=bool)
    filter_ns = np.zeros(n_ctrl if wrapper is not None else 0, dtype=np.int64)
    tally = FilterTally()
    measured = np.empty(0)
    clock, step = time.perf_counter_ns, mujoco.mj_step
    bar = {"desc": progress, "disable": progress is None, "unit": "step", "mininterval": 0.5}
    for k in tqdm(range(n_ctrl), **bar):
        mujoco.mj_forward(model, data)
        un = np.asarray(policy(k, data), dtype=np.float64)
        u_nominal[k] = un
        if wrapper is None:
            u = np.clip(un, lo, hi) if clip else un
        else:
            tic = clock()
            try:
                u, result = wrapper.filter_action(un), wrapper.last_result
            except MjcbfError:
                if not failures:
                    raise
                u, result = np.clip(un, lo, hi), None
            filter_ns[k] = clock() - tic
            if result is not None:
                tally.add(result)
                active[k] = result.active
            if after_filter is not None:
                after_filter(k, result)
        data.ctrl[:] = u
        u_applied[k] = data.ctrl
        for j in range(k * n_sub, (k + 1) * n_sub):
            step(model, data)
            value = measure(data)
            if j == 0:
                measured = np.empty((n_ctrl * n_sub, *np.shape(value)))
            measured[j] = value
            if after_physics_step is not None:
                after_physics_step(j, data)
    return Rollout(measured, u_nominal, u_applied, active, filter_ns, tally)
