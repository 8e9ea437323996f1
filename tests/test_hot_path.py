"""Issue 13: the hot path's shortcuts (kept views of MjData, the compiled clip and finiteness
check) give exactly the answers of what they replace."""

from __future__ import annotations

import copy
import gc
import itertools
import pickle
import weakref

import gymnasium as gym
import mujoco
import numpy as np
import pytest

from mjcbf import SafeActionWrapper, Sphere
from mjcbf.envs.model import ArmParameters, build_model
from mjcbf.envs.two_link_arm import TwoLinkArmEnv
from mjcbf.errors import InvalidActionError, InvalidParameterError, InvalidTypeError
from mjcbf.safety import CBFFilter, kernels
from mjcbf.safety.views import DataViews

MODEL = build_model(ArmParameters(gear=40.0))
ONE = [Sphere((0.0, -2.0), 0.2)]
# a ring of spheres along the tip's path (states outside all of them: feasible answers)
_ANGLES = [-np.pi / 2 - 0.35 + 0.3 * (k - 3.5) for k in range(8)]
EIGHT = [Sphere((1.9 * np.cos(a), 1.9 * np.sin(a)), 0.12) for a in _ANGLES]
ELBOW = [Sphere((-0.35, -1.25), 0.2)]  # near link2's origin, a body point
U = np.array([-1.0, 0.7])

_SPECIAL = [-np.inf, -2.0, -1.0, -0.0, 0.0, 0.5, 1.0, np.inf, np.nan]


def test_clipped_is_np_clip_to_the_bit() -> None:
    """Every combination of special values (signed zeros, infinities, NaN in x and in either
    bound), then random vectors: the same bytes as np.clip."""
    for xs, los, his in itertools.product(_SPECIAL, repeat=3):
        args = (np.array([xs]), np.array([los]), np.array([his]))
        with np.errstate(invalid="ignore"):
            expected = np.clip(*args)
        assert kernels.clipped(*args).tobytes() == expected.tobytes(), (xs, los, his)
    rng = np.random.default_rng(0)
    for _ in range(200):
        x, lo = rng.normal(size=5), -rng.uniform(0.0, 1.0, 5)
        assert kernels.clipped(x, lo, -lo).tobytes() == np.clip(x, lo, -lo).tobytes()


def test_finite_is_np_isfinite_all() -> None:
    for values in itertools.product(_SPECIAL, repeat=2):
        arr = np.array(values)
        assert kernels.finite(arr) == bool(np.isfinite(arr).all()), values
    assert kernels.finite(np.zeros((2, 3)))
    assert not kernels.finite(np.array([[0.0, 1e308], [np.nan, 0.0]]))


def _state(q: tuple[float, float], qd: tuple[float, float]) -> mujoco.MjData:
    data = mujoco.MjData(MODEL)
    data.qpos[:], data.qvel[:] = q, qd
    mujoco.mj_forward(MODEL, data)
    return data


def _states(n: int) -> list[mujoco.MjData]:
    rng = np.random.default_rng(1)
    return [
        _state((-np.pi / 2 - 0.35 + rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2)), (1.0, -0.3))
        for _ in range(n)
    ]


def _fresh(obstacles: list[Sphere], data: mujoco.MjData, point: str | None = None) -> np.ndarray:
    """The answer of a filter that never met another data object."""
    return CBFFilter(MODEL, obstacles, point, discretization="continuous").filter(data, U).u


@pytest.mark.parametrize(
    ("obstacles", "point"),
    [(ONE, None), (EIGHT, None), (ELBOW, "link2")],
    ids=["one row", "eight rows", "a body point"],
)
def test_a_filter_reads_each_data_it_is_given(obstacles: list[Sphere], point: str | None) -> None:
    """One filter over more data objects than DataViews keeps, twice round, one of them changed
    in place in between: every answer is that of a fresh filter on that data."""
    cbf = CBFFilter(MODEL, obstacles, point, discretization="continuous")
    datas = _states(7)
    expected = [_fresh(obstacles, d, point) for d in datas]
    assert len({e.tobytes() for e in expected}) >= 3  # the states differ in the answer
    if obstacles is EIGHT:  # outside every sphere: the kernel's own answers, feasible
        assert all(cbf.filter(d, U).feasible for d in datas)
    for _ in range(2):
        for data, u in zip(datas, expected, strict=True):
            assert cbf.filter(data, U).u.tobytes() == u.tobytes()
    moved = datas[0]
    moved.qpos[:] = (-np.pi / 2 - 0.2, 0.1)
    mujoco.mj_forward(MODEL, moved)
    assert cbf.filter(moved, U).u.tobytes() == _fresh(obstacles, moved, point).tobytes()


def test_build_qp_takes_a_list_and_refuses_a_wrong_shape() -> None:
    cbf = CBFFilter(MODEL, ONE)
    data = _states(1)[0]
    qp, _ = cbf.build_qp(data, [-1.0, 0.7])  # type: ignore[arg-type]
    assert qp.u_nominal.tolist() == [-1.0, 0.7]
    for bad in ([-1.0, 0.7, 0.0], [[-1.0, 0.7]], 0.5, "ab", [None, 1.0]):
        with pytest.raises(InvalidActionError, match="u_nominal"):
            cbf.build_qp(data, bad)  # type: ignore[arg-type]
    boxed, _ = cbf.build_qp(data, U, box=([-0.5, -0.5], [0.5, 0.5]))  # type: ignore[arg-type]
    assert boxed.lo is not None and boxed.lo.tolist() == [-0.5, -0.5]
    assert cbf.build_qp(data, U, box=(None, None))[0].lo is None
    bad_boxes = [
        ((np.zeros(3), np.zeros(3)), "shape"),
        ((np.zeros(2), np.zeros(3)), "shape"),
        ((np.zeros(2), None), "one side"),
        ((np.ones(2), -np.ones(2)), "lo <= hi"),
        ((np.full(2, np.nan), np.ones(2)), "NaN"),
        ((np.zeros(2), np.ones(2), np.ones(2)), "3 items"),
    ]
    for bad_box, why in bad_boxes:
        with pytest.raises(InvalidParameterError, match=why):
            cbf.build_qp(data, U, box=bad_box)  # type: ignore[arg-type]
    with pytest.raises(InvalidTypeError, match="box must be"):  # named, not NumPy's message
        cbf.build_qp(data, U, box=(["a", "b"], [0.0, 0.0]))  # type: ignore[arg-type]


@pytest.mark.parametrize("discretization", ["continuous", "sampled"])
def test_writing_into_the_bounds_of_a_built_qp_changes_nothing(discretization: str) -> None:
    """The QP's bounds are copies. Sampled, the filter's own path reads its static bounds (the
    compiled continuous path keeps a copy of its own anyway)."""
    cbf = CBFFilter(MODEL, ONE, discretization=discretization)
    data = _states(1)[0]
    before = cbf.filter(data, U).u.copy()
    cbf.reset()
    own, _ = cbf.build_qp(data, U)
    assert own.hi is not None and own.lo is not None
    own.hi[:], own.lo[:] = 100.0, -100.0
    assert cbf.bounds is not None and cbf.bounds[1].tolist() == [1.0, 1.0]
    assert cbf.filter(data, U).u.tobytes() == before.tobytes()


@pytest.mark.parametrize("how", ["deepcopy", "pickle"])
def test_a_copied_filter_reads_the_copied_data(how: str) -> None:
    """A filter and its data copied together: the copy answers for the copy's state, after the
    copy's data is moved, and the original still answers for its own."""
    cbf = CBFFilter(MODEL, ONE, discretization="continuous")
    data = _states(1)[0]
    before = cbf.filter(data, U).u.copy()  # the views of `data` are kept now
    pair = (cbf, data)
    cbf2, data2 = copy.deepcopy(pair) if how == "deepcopy" else pickle.loads(pickle.dumps(pair))
    data2.qpos[:] = (-np.pi / 2 - 0.1, 0.3)
    mujoco.mj_forward(data2.model, data2)
    assert cbf2.filter(data2, U).u.tobytes() == _fresh(ONE, data2).tobytes()
    assert cbf.filter(data, U).u.tobytes() == before.tobytes()


def _qpos_view(data: mujoco.MjData) -> tuple[np.ndarray]:
    return (data.qpos,)


def test_data_views_keep_the_last_few_and_follow_each() -> None:
    made: list[int] = []

    def make(data: mujoco.MjData) -> tuple[np.ndarray]:
        made.append(id(data))
        return (data.qpos,)

    views = DataViews(make)
    datas = [mujoco.MjData(MODEL) for _ in range(6)]
    for data in datas[:3]:
        assert views(data)[0] is views(data)[0]  # made once, then kept
    assert len(made) == 3
    for data in datas:  # more than it keeps: the oldest are made again, each its own
        qpos = views(data)[0]
        data.qpos[0] = 0.25
        assert qpos[0] == 0.25 and np.shares_memory(qpos, data.qpos)
    kept = DataViews(_qpos_view)  # a make that pickles
    kept(datas[0])
    assert len(copy.deepcopy(kept)._cache) == 0
    assert len(pickle.loads(pickle.dumps(kept))._cache) == 0
    del kept
    # an id met again for another data object (the first one died): its own views
    other = mujoco.MjData(MODEL)
    views._cache[id(other)] = (weakref.ref(datas[0]), make(datas[0]))
    assert np.shares_memory(views(other)[0], other.qpos)
    assert views._data is other  # the last data met: held
    # a view does not keep its data alive: only the last data met is held
    alive = [weakref.ref(d) for d in datas]
    del datas, data
    gc.collect()
    assert [r() is not None for r in alive] == [False] * 6


def test_clipped_refuses_unequal_shapes() -> None:
    for x, lo, hi in (
        (np.zeros(3), np.zeros(2), np.zeros(2)),
        (np.zeros(2), np.zeros(3), np.zeros(2)),
        (np.zeros(2), np.zeros(2), np.zeros(3)),
    ):
        with pytest.raises(ValueError, match="one shape"):
            kernels.clipped(x, lo, hi)


def test_the_wrapper_still_refuses_a_non_finite_action() -> None:
    env = SafeActionWrapper(TwoLinkArmEnv(), ONE)
    env.reset(seed=0)
    for bad in ([np.nan, 0.0], [0.0, np.inf], [-np.inf, 1.0]):
        with pytest.raises(InvalidActionError, match="finite"):
            env.step(np.array(bad))
    info = env.step(np.array([1e308, -1e308]))[4]  # finite: clipped to the action space
    applied, space = info["cbf"]["action"], env.action_space
    assert isinstance(space, gym.spaces.Box)
    assert np.all(applied >= space.low) and np.all(applied <= space.high)
    assert info["cbf"]["nominal_action"].tolist() == [1e308, -1e308]
