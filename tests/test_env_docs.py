"""Every registered mjcbf env documents itself in Gymnasium's sections, and what its docstring
states of its spaces and its episode length is what ``gymnasium.make`` builds.

The format parsed, in each env class's own docstring (``inspect.getdoc``):

- the sections, in Gymnasium's order, as lines ``## Description``, ``## Action Space``, ...,
  ``## Version History`` (``SECTIONS``);
- in ``## Action Space`` and ``## Observation Space``: a line holding ```Box(LOW, HIGH, (N,),
  DTYPE)```, where LOW and HIGH are numbers (every element's bound) or the words ``low, high``
  (each index's bounds are the table's); and a Markdown table with the columns ``Index``,
  ``Min``, ``Max`` and ``Unit``, one row per index 0 .. N-1, Min and Max numbers or sums of
  numbers and π (``-2.9 - π``);
- in ``## Episode End``: ``max_episode_steps=N``;
- in ``## Arguments``: a Google-style ``Args:`` block naming every argument of ``__init__``.

A Box line, a ``max_episode_steps`` line or a table header that names registered ids (in
backticks) holds for those ids only; one that names none holds for every id of the class.
"""

from __future__ import annotations

import ast
import inspect
import math
import operator
import re
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.registration import load_env_creator

import mjcbf  # registers the ids

SECTIONS = (
    "Description",
    "Action Space",
    "Observation Space",
    "Rewards",
    "Starting State",
    "Episode End",
    "Arguments",
    "Version History",
)
ENV_IDS = sorted(env_id for env_id in gym.registry if env_id.startswith("mjcbf/"))
BOX = re.compile(r"`Box\((?P<low>[^,]+), (?P<high>[^,]+), \((?P<n>\d+),\), (?P<dtype>\w+)\)`")
MAX_STEPS = re.compile(r"`max_episode_steps=(?P<steps>[\d_]+)`")
ID = re.compile(r"`(mjcbf/[\w-]+)`")
OPERATORS = {ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul}
RTOL = 1e-6  # float32 bounds are rounded inwards from the documented ones


def _class_of(env_id: str) -> type:
    entry_point = gym.spec(env_id).entry_point
    assert isinstance(entry_point, str)
    cls = load_env_creator(entry_point)
    assert isinstance(cls, type)
    return cls


def _doc(env_id: str) -> str:
    cls = _class_of(env_id)
    assert "__doc__" in vars(cls) and cls.__doc__, f"{cls.__name__} has no docstring of its own"
    doc = inspect.getdoc(cls)
    assert doc is not None
    return doc


def _sections(doc: str) -> dict[str, str]:
    """The text under each ``## `` heading, by its title."""
    parts = re.split(r"^## (.+)$", doc, flags=re.MULTILINE)
    return {title.strip(): body for title, body in zip(parts[1::2], parts[2::2], strict=True)}


def _holds_for(line: str, env_id: str) -> bool:
    """Whether a line (a Box line, a table header, ...) holds for ``env_id``."""
    named = [i for i in ID.findall(line) if i in gym.registry]
    return not named or env_id in named


def _one(lines: list[str], env_id: str, what: str) -> str:
    mine = [line for line in lines if _holds_for(line, env_id)]
    assert len(mine) == 1, f"{env_id}: expected one {what} line for it, got {mine}"
    return mine[0]


def _number(text: str) -> float:
    """A table cell or a Box bound: a number, π, or sums and products of them (``-2.9 - π``)."""

    def value(node: ast.AST) -> float:
        if isinstance(node, ast.Constant) and isinstance(node.value, (int, float)):
            return float(node.value)
        if isinstance(node, ast.Name) and node.id == "π":
            return math.pi
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
            return -value(node.operand) if isinstance(node.op, ast.USub) else value(node.operand)
        if isinstance(node, ast.BinOp) and type(node.op) in OPERATORS:
            return OPERATORS[type(node.op)](value(node.left), value(node.right))
        raise ValueError(f"not a number: {text!r}")

    return value(ast.parse(text.strip(), mode="eval").body)


def _table(section: str) -> tuple[str, list[dict[str, str]]]:
    """The first Markdown table of a section: its header line and its rows by column name."""
    lines = [line.strip() for line in section.splitlines() if line.strip().startswith("|")]
    assert len(lines) >= 3, f"no table in {section[:80]!r}"

    def cells(line: str) -> list[str]:
        return [cell.strip() for cell in line.strip("|").split("|")]

    header = cells(lines[0])
    assert set(cells(lines[1])) <= {"---", ":---", "---:", ":---:"}, lines[1]
    columns = [re.sub(r"\s*\(.*\)$", "", name) for name in header]  # "Action (`id`'s bounds)"
    for name in ("Index", "Min", "Max", "Unit"):
        assert name in columns, f"table header {header} has no {name} column"
    rows = [dict(zip(columns, cells(line), strict=True)) for line in lines[2:]]
    return lines[0], rows


def _check_space(section: str, env_id: str, space: Any) -> None:
    assert isinstance(space, gym.spaces.Box), space
    box = BOX.search(_one([ln for ln in section.splitlines() if BOX.search(ln)], env_id, "Box"))
    assert box is not None
    n = int(box["n"])
    assert space.shape == (n,), f"{env_id}: documented ({n},), built {space.shape}"
    assert space.dtype == np.dtype(box["dtype"]), f"{env_id}: {box['dtype']} vs {space.dtype}"
    header, rows = _table(section)
    assert [row["Index"] for row in rows] == [str(i) for i in range(n)], f"{env_id}: indices"
    assert all(row["Unit"] for row in rows), f"{env_id}: a row without a unit"
    per_index = (box["low"], box["high"]) == ("low", "high")
    if not per_index:
        np.testing.assert_allclose(space.low, _number(box["low"]), rtol=RTOL, atol=0)
        np.testing.assert_allclose(space.high, _number(box["high"]), rtol=RTOL, atol=0)
    holds = _holds_for(header, env_id)
    assert holds or not per_index, f"{env_id}: bounds per index, but the table is another id's"
    if holds:
        low = [_number(row["Min"]) for row in rows]
        high = [_number(row["Max"]) for row in rows]
        np.testing.assert_allclose(space.low, low, rtol=RTOL, atol=0, err_msg=f"{env_id} Min")
        np.testing.assert_allclose(space.high, high, rtol=RTOL, atol=0, err_msg=f"{env_id} Max")


def _arguments(section: str) -> set[str]:
    """The names an ``Args:`` block documents (``a, b:`` documents both)."""
    assert re.search(r"^Args:$", section, flags=re.MULTILINE), "no Args: block"
    block = section.split("Args:", 1)[1]
    names = re.findall(r"^    (\*{0,2}\w+(?:, \w+)*):", block, flags=re.MULTILINE)
    return {name.strip() for group in names for name in group.split(",")}


def test_every_mjcbf_env_is_found() -> None:
    assert set(ENV_IDS) >= {
        mjcbf.ENV_ID,
        mjcbf.REACH_ENV_ID,
        mjcbf.REACH_V1_ENV_ID,
        mjcbf.ARM7_ENV_ID,
        mjcbf.ARM7_REACH_ENV_ID,
    }


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_the_docstring_has_gymnasiums_sections_in_order(env_id: str) -> None:
    doc = _doc(env_id)
    headings = re.findall(r"^## (.+)$", doc, flags=re.MULTILINE)
    assert [h.strip() for h in headings] == list(SECTIONS)
    for title, body in _sections(doc).items():
        assert body.strip(), f"{env_id}: section {title!r} is empty"


@pytest.mark.filterwarnings("ignore:.*is out of date")
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_the_documented_spaces_and_episode_length_are_the_envs(env_id: str) -> None:
    sections = _sections(_doc(env_id))
    env = gym.make(env_id)
    try:
        _check_space(sections["Action Space"], env_id, env.action_space)
        _check_space(sections["Observation Space"], env_id, env.observation_space)
        lines = [ln for ln in sections["Episode End"].splitlines() if MAX_STEPS.search(ln)]
        steps = MAX_STEPS.search(_one(lines, env_id, "max_episode_steps"))
        assert steps is not None
        assert int(steps["steps"]) == gym.spec(env_id).max_episode_steps
        assert env.spec is not None and env.spec.max_episode_steps == int(steps["steps"])
    finally:
        env.close()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_every_argument_is_documented(env_id: str) -> None:
    cls = _class_of(env_id)
    params = inspect.signature(cls).parameters.values()  # those of __init__, without self
    expected = {("**" if p.kind is p.VAR_KEYWORD else "") + p.name for p in params}
    assert _arguments(_sections(_doc(env_id))["Arguments"]) == expected
