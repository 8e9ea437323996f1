"""The env-step side of ``mjcbf bench speed``: ``env.step`` raw and wrapped, what the wrapper's
own simulations cost in physics steps, and the async vector env's throughput.

- :class:`EnvStepCase`: one ``env.step`` callable, raw or behind ``SafeActionWrapper``, on
  ``mjcbf/TwoLinkArm-v0`` (the README's PD or random actions) or ``mjcbf/Arm7-v0`` (random
  servo targets, the whole-body filter of the any-robot issue against its box).
- :func:`count_physics_steps`: the ``mj_step`` physics steps that a case makes per env step,
  counted (not timed) on an untimed pass. The wrapper's simulations (the sampled-data condition's
  one-period predictions and the braking shield's rollouts, ``docs/torque_limits.md``) are what
  its guarantee rests on. Counted, and priced at the run's own median ``mj_step``, they bound the
  wrapped / raw ratio from below for any code that runs them: ``1 + n T_step / T_raw``
  (:func:`physics_bounds`).
- :func:`vector_throughput`: ``gymnasium.make_vec(..., "async")`` with 1 and 2 workers.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any
from unittest import mock

import mujoco
import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

RANDOM_ACTIONS = 100_000  # the random-action cases cycle through this many
ARM_ENV, ARM7_ENV = "mjcbf/TwoLinkArm-v0", "mjcbf/Arm7-v0"
ENV_POLICIES = {  # what EnvStepCase's policies are, for results.json
    "pd": "PD kp=4, kd=2 to r=[-pi/2, 0], untimed",
    "random": "uniform in [-1, 1] per step (seed 0), from the env's random resets",
    "random_targets": "servo targets uniform in the ctrlrange per step (seed 0), from the env's "
    "random resets (the box placed anew)",
}
# the wrapper of each task: (obstacles, keyword arguments) made by _wrap
ARM_SPHERE = ((0.0, -2.0), 0.2)  # the paper's obstacle: centre [m], radius [m]
# (τ_d [s], γ of α(h̃) = γ h̃ [1/s]) of each task's wrapper: the paper's, docs/wholebody.md's
FILTER_OF = {ARM_ENV: (1.8, 1.0), ARM7_ENV: (0.2, 10.0)}


def _wrap(env: Any, task: str, discretization: str, shield: str) -> Any:
    """``SafeActionWrapper`` of the task: the paper's sphere at the arm's end effector, or the
    Arm7 box against every collision geom of link1 and below."""
    import mjcbf
    from mjcbf.safety.barriers import Sphere

    tau_d, gamma = FILTER_OF[task]
    options: dict[str, Any] = {"discretization": discretization, "shield": shield}
    if task == ARM_ENV:
        (centre, radius) = ARM_SPHERE
        obstacles = [Sphere(center=centre, radius=radius)]
        return mjcbf.SafeActionWrapper(env, obstacles, None, tau_d, gamma, **options)
    robot = mjcbf.Subtree("link1")
    return mjcbf.SafeActionWrapper(
        env, [mjcbf.Geom("obstacle")], None, tau_d, gamma, robot=robot, **options
    )


class EnvStepCase:
    """``env.step`` of a task (as ``gym.make`` returns it), raw or wrapped.

    ``policy="pd"`` (``mjcbf/TwoLinkArm-v0`` only): the README's stiff PD towards r = [−π/2, 0]
    (the tip at the obstacle's centre), computed outside the timed call; each round starts from
    the paper scenario, so the filter is inactive on the approach and active while it holds the
    tip on the boundary. ``"random"``: a fresh uniform action per step from the action space
    (the same sequence for every case: seed 0), from the env's own random starts (an untrained
    RL policy).

    Args:
        wrapper: The wrapper's ``discretization`` ("sampled", "continuous") or None: raw.
        shield: The wrapper's ``shield`` ("on", "off", "auto").
        policy: "pd" or "random".
        task: ``ARM_ENV`` or ``ARM7_ENV``.
    """

    def __init__(
        self,
        wrapper: str | None,
        shield: str = "off",
        policy: str = "pd",
        task: str = ARM_ENV,
    ) -> None:
        import gymnasium as gym

        import mjcbf  # noqa: F401  (registers the env ids)
        from mjcbf.safety.controllers import PDController

        env = gym.make(task)
        if wrapper is not None:
            env = _wrap(env, task, wrapper, shield)
        self.env, self.wrapped, self.policy, self.task = env, wrapper is not None, policy, task
        base: Any = env.unwrapped
        self.model: mujoco.MjModel = base.model
        self._data = base.data
        self._pd = (
            PDController(base.model, reference=(-np.pi / 2, 0.0), kp=4.0, kd=2.0)
            if policy == "pd"
            else None
        )
        space: Any = env.action_space  # a Box (both tasks)
        rng = np.random.default_rng(0)
        self._random = rng.uniform(space.low, space.high, (RANDOM_ACTIONS, base.model.nu))
        self._random = self._random.astype(space.dtype)
        self._k = 0
        self._action: Array = np.zeros(base.model.nu)
        self.steps = 0
        self.active = 0
        self.cost = 0.0
        self.reset()

    def reset(self) -> None:
        if self._pd is None:
            self.env.reset(seed=self._k)
        else:
            self.env.reset(seed=0, options={"scenario": "paper"})
        self._next_action()

    def _next_action(self) -> None:
        if self._pd is None:
            self._action = self._random[self._k % RANDOM_ACTIONS]
            self._k += 1
        else:
            self._action = np.clip(self._pd(self._data), -1.0, 1.0)

    def step(self) -> None:
        _, _, terminated, truncated, info = self.env.step(self._action)
        self.steps += 1
        self.cost += float(info["cost"])
        if self.wrapped:
            self.active += int(info["cbf"]["active"])
        if terminated or truncated:
            self.reset()
            return
        self._next_action()


# (key, label, task, discretization or None, shield, policy, the raw case of the same policy)
ENV_CASES = (
    ("env_step_raw", "env.step, TwoLinkArm-v0 raw", ARM_ENV, None, "off", "pd", ""),
    (
        "env_step_wrapped",
        "env.step, SafeActionWrapper (sampled, no shield)",
        ARM_ENV,
        "sampled",
        "off",
        "pd",
        "env_step_raw",
    ),
    (
        "env_step_wrapped_shield",
        "env.step, SafeActionWrapper (sampled + braking shield, default)",
        ARM_ENV,
        "sampled",
        "on",
        "pd",
        "env_step_raw",
    ),
    (
        "env_step_wrapped_continuous",
        "env.step, SafeActionWrapper (continuous)",
        ARM_ENV,
        "continuous",
        "off",
        "pd",
        "env_step_raw",
    ),
    (
        "env_step_raw_random",
        "env.step, TwoLinkArm-v0 raw, random actions",
        ARM_ENV,
        None,
        "off",
        "random",
        "",
    ),
    (
        "env_step_wrapped_shield_random",
        "env.step, SafeActionWrapper (default), random actions",
        ARM_ENV,
        "sampled",
        "on",
        "random",
        "env_step_raw_random",
    ),
    (
        "env_step_arm7_raw",
        "env.step, Arm7-v0 raw, random servo targets",
        ARM7_ENV,
        None,
        "off",
        "random",
        "",
    ),
    (
        "env_step_arm7_wrapped",
        "env.step, Arm7-v0 + whole-body SafeActionWrapper (default), random servo targets",
        ARM7_ENV,
        "sampled",
        "auto",
        "random",
        "env_step_arm7_raw",
    ),
)
RAW_OF = {key: raw for key, *_, raw in ENV_CASES if raw}  # wrapped case -> its raw case
TASK_OF = {key: task for key, _, task, *_ in ENV_CASES}
# the median mj_step of each task's model: the speed benchmark's case keys (mujoco_cases)
MJ_STEP_OF = {ARM_ENV: "mj_step_rk4", ARM7_ENV: "mj_step_arm7"}


def env_cases(case_type: Any) -> tuple[list[Any], list[EnvStepCase]]:
    """``case_type`` (the speed benchmark's ``Case``) for every entry of ``ENV_CASES``, and the
    ``EnvStepCase`` behind each."""
    cases, envs = [], []
    for key, label, task, wrapper, shield, policy, raw in ENV_CASES:
        env = EnvStepCase(wrapper, shield, policy, task)
        nominal = ENV_POLICIES["random_targets" if task == ARM7_ENV else policy]
        info = {"task": task, "wrapper": wrapper, "shield": shield, "nominal": nominal}
        if raw:
            info["raw"] = raw
        cases.append(case_type(key, label, "env", env.step, info=info, before_round=env.reset))
        envs.append(env)
    return cases, envs


def arm7_step_case(case_type: Any) -> Any:
    """One ``mj_step`` of Arm7-v0's model (Euler, 2 ms) from a reset state (info: the price of
    the wrapper's physics steps on that task)."""
    import gymnasium as gym

    import mjcbf  # noqa: F401  (registers the env ids)

    base: Any = gym.make(ARM7_ENV).unwrapped
    base.reset(seed=0)
    model, data = base.model, base.data
    start = np.zeros(mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_INTEGRATION))
    mujoco.mj_getState(model, data, start, mujoco.mjtState.mjSTATE_INTEGRATION)

    def reset_step() -> None:
        mujoco.mj_setState(model, data, start, mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(model, data)

    return case_type(
        MJ_STEP_OF[ARM7_ENV],
        "mj_step, Arm7-v0 (Euler 2 ms) (info)",
        "mujoco",
        lambda: mujoco.mj_step(model, data),
        before_round=reset_step,
    )


def count_physics_steps(case: EnvStepCase, env_steps: int) -> int:
    """``mj_step`` physics steps (``nstep`` summed) made in ``env_steps`` calls of
    ``case.step``, counted by wrapping ``mujoco.mj_step`` for the pass (untimed; restored)."""
    count = 0
    step = mujoco.mj_step

    def counting(m: mujoco.MjModel, d: mujoco.MjData, nstep: int = 1) -> None:
        nonlocal count
        count += nstep
        step(m, d, nstep)

    with mock.patch.object(mujoco, "mj_step", counting):
        for _ in range(env_steps):
            case.step()
    return count


def physics_bounds(counts: dict[str, float], medians: dict[str, float]) -> list[dict[str, Any]]:
    """Per wrapped case: the wrapper's own physics steps per env step (its count less its raw
    case's, same policy) and the least wrapped / raw ratio they allow,
    1 + n · median(mj_step) / median(raw step)."""
    out: list[dict[str, Any]] = []
    for key, raw in RAW_OF.items():
        step_key = MJ_STEP_OF[TASK_OF[key]]
        if key not in counts or raw not in counts or not {key, raw, step_key} <= set(medians):
            continue
        extra = counts[key] - counts[raw]
        bound = 1.0 + extra * medians[step_key] / medians[raw]
        out.append(
            {
                "case": key,
                "raw": raw,
                "mj_step_case": step_key,
                "physics_steps_per_env_step": counts[key],
                "raw_physics_steps_per_env_step": counts[raw],
                "filter_physics_steps_per_env_step": extra,
                "least_ratio": bound,
                "ratio": medians[key] / medians[raw],
            }
        )
    return out


def count_all(envs: Sequence[EnvStepCase], keys: Sequence[str], env_steps: int) -> dict[str, float]:
    """Mean ``mj_step`` physics steps per env step of every case (:func:`count_physics_steps`
    over ``env_steps`` steps, after which each case resets)."""
    counts: dict[str, float] = {}
    for key, env in zip(keys, envs, strict=True):
        env.reset()
        counts[key] = count_physics_steps(env, env_steps) / env_steps
    return counts


# --- processes: gymnasium.make_vec(..., "async") ----------------------------------------------

VECTOR_WORKERS = (1, 2)  # sub-envs (worker processes) of the async vector env
VECTOR_SECONDS = 8.0  # [s] of wall time per worker count
VECTOR_TARGET = 1.7  # issue 13: throughput of 2 workers / 1 worker, nothing else running


def _vector_safe_arm(env: Any) -> Any:
    """The wrapper each async worker builds around its sub-env (default filter: sampled +
    braking shield, against the env's own obstacle)."""
    return _wrap(env, ARM_ENV, "sampled", "auto")


def vector_throughput(seconds: float) -> dict[str, Any]:
    """Env steps per second of ``gymnasium.make_vec(ARM_ENV, n, vectorization_mode="async",
    wrappers=[SafeActionWrapper])`` with the default filter in every sub-env, for n = 1 and 2
    workers: random actions (seed 0) from the env's random resets (autoreset), ``seconds`` of
    wall time per n after 50 untimed vector steps. The ratio is the issue's "2 workers / 1"."""
    import gymnasium as gym

    import mjcbf  # noqa: F401  (registers the env ids)

    rates: dict[str, float] = {}
    for n in VECTOR_WORKERS:
        envs = gym.make_vec(ARM_ENV, n, vectorization_mode="async", wrappers=[_vector_safe_arm])
        try:
            envs.reset(seed=0)
            actions = np.random.default_rng(0).uniform(-1.0, 1.0, (RANDOM_ACTIONS, n, 2))
            for k in range(50):
                envs.step(actions[k])
            steps, tic = 0, time.perf_counter()
            while time.perf_counter() - tic < seconds:
                envs.step(actions[(50 + steps) % RANDOM_ACTIONS])
                steps += 1
            rates[str(n)] = steps * n / (time.perf_counter() - tic)
        finally:
            envs.close()
    ratio = rates["2"] / rates["1"]
    return {
        "label": 'gymnasium.make_vec(TwoLinkArm-v0, n, vectorization_mode="async", '
        "wrappers=[SafeActionWrapper]), default filter, random actions",
        "seconds_per_n": seconds,
        "env_steps_per_s": rates,
        "ratio_2_over_1": ratio,
        "target": VECTOR_TARGET,
        "met": ratio >= VECTOR_TARGET,
    }
