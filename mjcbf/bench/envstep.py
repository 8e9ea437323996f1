"""The env-step side of ``mjcbf bench speed``: ``env.step`` raw and wrapped, the physics steps
of the wrapper's own simulations, and the async vector env's throughput.

- :class:`EnvStepCase`: one ``env.step`` callable, raw or behind ``SafeActionWrapper``, on
  ``mjcbf/TwoLinkArm-v0`` (against its own obstacle, the wrapper's defaults; the README's PD or
  random actions) or ``mjcbf/Arm7-v0`` (random servo targets; the whole-body filter of the
  wholebody suite, link1's subtree against the box).
- :func:`count_physics_steps` and :func:`count_like_timing`: the ``mj_step`` physics steps that a
  case makes per env step, counted on an untimed pass that repeats the timed rounds (reset,
  warm-up, as many steps as were timed). The wrapper's simulations (the sampled-data
  condition's one-period predictions and the braking shield's rollouts,
  ``docs/torque_limits.md``) are what its guarantee rests on. Priced at the least time measured
  for one ``mj_step``, they give :func:`physics_bounds`: the ratio of mean times that
  single-threaded code running the same simulations, and nothing else, would have.
- :func:`vector_throughput`: ``gymnasium.make_vec(..., "async")`` with 1 and 2 workers.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple, Protocol
from unittest import mock

import mujoco
import numpy as np
from numpy.typing import NDArray

from mjcbf import ARM7_ENV_ID, ENV_ID

Array = NDArray[np.float64]

RANDOM_ACTIONS = 100_000  # the random-action cases cycle through this many
ENV_POLICIES = {  # what EnvStepCase's policies are, for results.json
    "pd": "PD kp=4, kd=2 to r=[-pi/2, 0], untimed",
    "random": "uniform in [-1, 1] per step (seed 0), from the env's random resets",
    "random_targets": "servo targets uniform in the ctrlrange per step (seed 0), from the env's "
    "random resets (the box placed anew)",
}


def _wrap(env: Any, task: str, discretization: str, shield: str) -> Any:
    """``SafeActionWrapper`` of the task: the arm's end effector against the env's own obstacle
    (the paper's sphere) with the wrapper's defaults, or, on Arm7, the wholebody suite's filter
    (every collision geom of link1's subtree against the box)."""
    import mjcbf
    from mjcbf.bench import wholebody

    options: dict[str, Any] = {"discretization": discretization, "shield": shield}
    if task == ENV_ID:
        return mjcbf.SafeActionWrapper(env, env.unwrapped.obstacles, **options)
    return wholebody.body_wrapper(env, "link1", ("obstacle",), **options)


class EnvStepCase:
    """``env.step`` of a task (as ``gym.make`` returns it), raw or wrapped.

    ``policy="pd"`` (``mjcbf/TwoLinkArm-v0`` only): the README's stiff PD towards r = [−π/2, 0]
    (the tip at the obstacle's centre), computed after each timed call (``next_action``, the
    timing loop's untimed hook); each round starts from
    the paper scenario, so the filter is inactive on the approach and active while it holds the
    tip on the boundary. ``"random"``: a fresh uniform action per step from the action space
    (the same sequence for every case: seed 0), from the env's own random starts (an untrained
    RL policy).

    Args:
        wrapper: The wrapper's ``discretization`` ("sampled", "continuous") or None: raw.
        shield: The wrapper's ``shield`` ("on", "off", "auto").
        policy: "pd" (``mjcbf.ENV_ID`` only) or "random".
        task: ``mjcbf.ENV_ID`` or ``mjcbf.ARM7_ENV_ID``.
    """

    def __init__(
        self,
        wrapper: str | None,
        shield: str = "off",
        policy: str = "pd",
        task: str = ENV_ID,
    ) -> None:
        import gymnasium as gym

        from mjcbf.safety.controllers import PDController

        if policy not in ("pd", "random") or (policy == "pd" and task != ENV_ID):
            raise ValueError(f"policy {policy!r} on {task}: 'pd' is the arm's, 'random' any")
        env = gym.make(task)
        if wrapper is not None:
            env = _wrap(env, task, wrapper, shield)
        self.env, self.wrapped = env, wrapper is not None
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
        self._fresh = False
        self.round_starts: list[int] = []
        self.steps = 0
        self.active = 0
        self.cost = 0.0
        self.reset()

    def reset(self) -> None:
        """A new episode (random: from seed k, the next index of the action sequence) and its
        first action."""
        if self._pd is None:
            self.env.reset(seed=self._k)
        else:
            self.env.reset(seed=0, options={"scenario": "paper"})
        self._set_action()
        self._fresh = True  # the action of the coming step is set already

    def start_round(self, k: int | None = None) -> None:
        """Reset for a round (the timed one's ``before_round``), from action index ``k`` (None:
        where the sequence is); the index is kept in ``round_starts`` so that a later pass can
        replay the round."""
        if k is not None:
            self._k = k
        self.round_starts.append(self._k)
        self.reset()

    def _set_action(self) -> None:
        if self._pd is None:
            self._action = self._random[self._k % RANDOM_ACTIONS]
            self._k += 1
        else:
            self._action = np.clip(self._pd(self._data), -1.0, 1.0)

    def step(self) -> None:
        """The timed call: ``env.step`` with the action set before it (and a reset when the
        episode ends)."""
        _, _, terminated, truncated, info = self.env.step(self._action)
        self.steps += 1
        self.cost += float(info["cost"])
        if self.wrapped:
            self.active += int(info["cbf"]["active"])
        self._fresh = False
        if terminated or truncated:
            self.reset()

    def next_action(self) -> None:
        """Untimed, after each timed call: the policy's next action (none after a reset, which
        set it)."""
        if not self._fresh:
            self._set_action()
        self._fresh = True

    def advance(self) -> None:
        """One env step and the next action (untimed use)."""
        self.step()
        self.next_action()


class EnvCaseSpec(NamedTuple):
    """One env-step case: its key and label, the task, the wrapper's discretization (None:
    raw) and shield, the policy, and the raw case of the same task and policy that its ratio
    divides by ("" for a raw case)."""

    key: str
    label: str
    task: str
    wrapper: str | None
    shield: str
    policy: str
    raw: str


ENV_CASES = (
    EnvCaseSpec("env_step_raw", "env.step, TwoLinkArm-v0 raw", ENV_ID, None, "off", "pd", ""),
    EnvCaseSpec(
        "env_step_wrapped",
        "env.step, SafeActionWrapper (sampled, no shield)",
        ENV_ID,
        "sampled",
        "off",
        "pd",
        "env_step_raw",
    ),
    EnvCaseSpec(
        "env_step_wrapped_shield",
        "env.step, SafeActionWrapper (sampled + braking shield, default)",
        ENV_ID,
        "sampled",
        "on",
        "pd",
        "env_step_raw",
    ),
    EnvCaseSpec(
        "env_step_wrapped_continuous",
        "env.step, SafeActionWrapper (continuous)",
        ENV_ID,
        "continuous",
        "off",
        "pd",
        "env_step_raw",
    ),
    EnvCaseSpec(
        "env_step_raw_random",
        "env.step, TwoLinkArm-v0 raw, random actions",
        ENV_ID,
        None,
        "off",
        "random",
        "",
    ),
    EnvCaseSpec(
        "env_step_wrapped_shield_random",
        "env.step, SafeActionWrapper (default), random actions",
        ENV_ID,
        "sampled",
        "on",
        "random",
        "env_step_raw_random",
    ),
    EnvCaseSpec(
        "env_step_arm7_raw",
        "env.step, Arm7-v0 raw, random servo targets",
        ARM7_ENV_ID,
        None,
        "off",
        "random",
        "",
    ),
    EnvCaseSpec(
        "env_step_arm7_wrapped",
        "env.step, Arm7-v0 + whole-body SafeActionWrapper (default), random servo targets",
        ARM7_ENV_ID,
        "sampled",
        "auto",
        "random",
        "env_step_arm7_raw",
    ),
)
RAW_OF = {c.key: c.raw for c in ENV_CASES if c.raw}  # wrapped case -> its raw case
# the speed benchmark's mj_step case of each task's model (speed.mujoco_cases, arm7_mj_step)
MJ_STEP_OF = {ENV_ID: "mj_step_rk4", ARM7_ENV_ID: "mj_step_arm7"}


class EnvCase(NamedTuple):
    """One entry of ``ENV_CASES``, built: its key, label, the case and what results.json says of
    it (task, wrapper, shield, nominal policy and, when wrapped, the raw case of its ratio)."""

    key: str
    label: str
    env: EnvStepCase
    info: dict[str, Any]


def env_cases() -> list[EnvCase]:
    """Every entry of ``ENV_CASES``, built."""
    cases = []
    for c in ENV_CASES:
        env = EnvStepCase(c.wrapper, c.shield, c.policy, c.task)
        nominal = ENV_POLICIES["random_targets" if c.task == ARM7_ENV_ID else c.policy]
        info = {"task": c.task, "wrapper": c.wrapper, "shield": c.shield, "nominal": nominal}
        if c.raw:
            info["raw"] = c.raw
        cases.append(EnvCase(c.key, c.label, env, info))
    return cases


def arm7_mj_step() -> tuple[Callable[[], None], Callable[[], None]]:
    """(one ``mj_step`` of Arm7-v0's model (Euler, 2 ms), the reset to the state it starts
    from): the price of a physics step of the wrapper's on that task."""
    import gymnasium as gym

    base: Any = gym.make(ARM7_ENV_ID).unwrapped
    base.reset(seed=0)
    model, data = base.model, base.data
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    start = np.zeros(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, start, spec)

    def reset() -> None:
        mujoco.mj_setState(model, data, start, spec)
        mujoco.mj_forward(model, data)

    return (lambda: mujoco.mj_step(model, data)), reset


class Stepped(Protocol):
    """What the counts need of a case: ``advance`` (one env step, untimed) and ``start_round``
    (a reset from action index k)."""

    def advance(self) -> None: ...

    def start_round(self, k: int | None = None) -> None: ...

    round_starts: list[int]


def count_physics_steps(case: Stepped, env_steps: int) -> int:
    """``mj_step`` physics steps (``nstep`` summed) made in ``env_steps`` calls of
    ``case.advance``, counted by wrapping ``mujoco.mj_step`` for the pass (restored after it, also
    when a step raises)."""
    count = 0
    step = mujoco.mj_step

    def counting(m: mujoco.MjModel, d: mujoco.MjData, nstep: int = 1) -> None:
        nonlocal count
        count += nstep
        step(m, d, nstep)

    with mock.patch.object(mujoco, "mj_step", counting):
        for _ in range(env_steps):
            case.advance()
    return count


def count_like_timing(case: Stepped, rounds: Sequence[tuple[int, int]]) -> float:
    """Mean physics steps per env step over a replay of the timed rounds, given as (untimed,
    timed) calls: per round the same start (``round_starts``, its last entries) and so the same
    episodes and actions, the untimed steps, then the counted ones."""
    steps = count = 0
    starts = case.round_starts[len(case.round_starts) - len(rounds) :]
    for (untimed, timed), k in zip(rounds, starts, strict=True):
        case.start_round(k)
        for _ in range(untimed):
            case.advance()
        count += count_physics_steps(case, timed)
        steps += timed
    return count / max(steps, 1)


def physics_bounds(
    counts: dict[str, float], stats: dict[str, dict[str, Any]]
) -> list[dict[str, Any]]:
    """Per wrapped case: the wrapper's own physics steps per env step, n (its count less its raw
    case's, same policy), and ``physics_ratio`` = 1 + n · min(mj_step) / mean(raw step), the
    ratio of mean times of a wrapper that did nothing but these physics steps, each as fast as
    the fastest ``mj_step`` measured; next to ``ratio``, the measured mean(wrapped) / mean(raw)
    (means, not medians: times per env step add up in the mean)."""
    out: list[dict[str, Any]] = []
    for key, raw, task in ((c.key, c.raw, c.task) for c in ENV_CASES if c.raw):
        step_key = MJ_STEP_OF[task]
        if key not in counts or raw not in counts or not {key, raw, step_key} <= set(stats):
            continue
        extra = counts[key] - counts[raw]
        raw_mean = stats[raw]["mean_us"]
        out.append(
            {
                "case": key,
                "raw": raw,
                "mj_step_case": step_key,
                "physics_steps_per_env_step": counts[key],
                "raw_physics_steps_per_env_step": counts[raw],
                "filter_physics_steps_per_env_step": extra,
                "physics_ratio": 1.0 + extra * stats[step_key]["min_us"] / raw_mean,
                "ratio": stats[key]["mean_us"] / raw_mean,
            }
        )
    return out


# --- processes: gymnasium.make_vec(..., "async") ----------------------------------------------

VECTOR_WORKERS = (1, 2)  # sub-envs (worker processes) of the async vector env
VECTOR_STEPS = 4000  # timed vector steps per worker count, all rounds together (~8 s for 1)
VECTOR_ROUNDS = 8  # timed rounds, alternating between 1 and 2 workers
VECTOR_TARGET = 1.7  # issue 13: throughput of 2 workers / 1 worker, nothing else running


def _vector_safe_arm(env: Any) -> Any:
    """The wrapper each async worker builds around its sub-env (default filter: sampled +
    braking shield, against the env's own obstacle)."""
    return _wrap(env, ENV_ID, "sampled", "auto")


def vector_throughput(steps: int, rounds: int = VECTOR_ROUNDS) -> dict[str, Any]:
    """Env steps per second of ``gymnasium.make_vec(mjcbf.ENV_ID, n, vectorization_mode="async",
    wrappers=[SafeActionWrapper])`` with the default filter in every sub-env, for n = 1 and 2
    workers: random actions (seed 0) from the env's random resets (autoreset), after 50 untimed
    vector steps.

    Both vector envs stay open and take ``steps`` timed vector steps each, in ``rounds`` rounds
    that alternate between them (a change of load falls on both alike). Sub-env 0 gets the same
    seed and actions in both, so it simulates the same trajectory: the two workers' run does the
    one worker's work and a second sub-env's besides (the filter's cost varies a lot from state
    to state, so equal times would not be equal work). ``ratio_2_over_1``, the issue's "2
    workers / 1", is the ratio of the total rates; each round's ratio is kept too, and their
    median."""
    import gymnasium as gym

    if steps < 1:
        raise ValueError(f"steps must be at least 1, got {steps!r}")
    rounds = max(1, min(rounds, steps))
    per_round = [steps // rounds + (1 if k < steps % rounds else 0) for k in range(rounds)]
    vectors: dict[int, Any] = {}
    done = {n: 0 for n in VECTOR_WORKERS}
    busy = {n: 0.0 for n in VECTOR_WORKERS}
    ratios: list[float] = []
    actions = np.random.default_rng(0).uniform(-1.0, 1.0, (RANDOM_ACTIONS, max(VECTOR_WORKERS), 2))
    try:
        for n in VECTOR_WORKERS:
            vectors[n] = gym.make_vec(
                ENV_ID, n, vectorization_mode="async", wrappers=[_vector_safe_arm]
            )
            vectors[n].reset(seed=0)
            for k in range(50):
                vectors[n].step(actions[k, :n])
        for r, count in enumerate(per_round):
            rate = {}
            order = list(vectors.items())
            for n, envs in order if r % 2 == 0 else order[::-1]:  # who goes first alternates
                tic = time.perf_counter()
                for j in range(done[n], done[n] + count):
                    envs.step(actions[(50 + j) % RANDOM_ACTIONS, :n])
                elapsed = time.perf_counter() - tic
                done[n] += count
                busy[n] += elapsed
                rate[n] = count * n / elapsed
            ratios.append(rate[2] / rate[1])
    finally:
        for envs in vectors.values():
            envs.close()
    rates = {str(n): done[n] * n / busy[n] for n in VECTOR_WORKERS}
    ratio = rates["2"] / rates["1"]
    return {
        "label": 'gymnasium.make_vec(TwoLinkArm-v0, n, vectorization_mode="async", '
        "wrappers=[SafeActionWrapper]), default filter, random actions",
        "vector_steps_per_n": steps,
        "seconds_per_n": {str(n): busy[n] for n in VECTOR_WORKERS},
        "rounds": rounds,
        "env_steps_per_s": rates,
        "ratio_2_over_1": ratio,
        "ratio_per_round": ratios,
        "ratio_median_of_rounds": float(np.median(ratios)),
        "target": VECTOR_TARGET,
        "met": ratio >= VECTOR_TARGET,
    }
