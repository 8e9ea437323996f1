"""Headless rendering of runs to MP4 and the paper's figures (Figs. 4-11) as PNG.

Importing this package first imports :mod:`mjcbf.viz.gl`, which sets ``MUJOCO_GL`` (egl, else
osmesa) when the user has not and ``mujoco`` is not imported yet (``import mjcbf`` does not).
MuJoCo reads the variable once, at its own first import, so a program that renders should set
it, or import ``mjcbf.viz``, before anything imports ``mujoco``; if it did neither,
:func:`mjcbf.viz.gl.require_rendering` (called before the first render) switches MuJoCo's
offscreen context to the headless backend when it can, else raises with the fix.

The video and figure functions load lazily (``from mjcbf.viz import write_video`` imports
``mjcbf.viz.video``; matplotlib is imported only for figures), so ``import mjcbf.viz`` is cheap.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from mjcbf.viz import gl as gl  # first: chooses MUJOCO_GL before mujoco is imported

if TYPE_CHECKING:
    from mjcbf.viz.figures import (
        V_figure,
        ctrl_figure,
        film_strip_figure,
        h_figure,
        q_figure,
        torque_figure,
        write_figures,
    )
    from mjcbf.viz.gl import require_rendering
    from mjcbf.viz.video import recording, render_frames, write_comparison_video, write_video

_LAZY = {
    "render_frames": "mjcbf.viz.video",
    "recording": "mjcbf.viz.video",
    "write_video": "mjcbf.viz.video",
    "write_comparison_video": "mjcbf.viz.video",
    "write_figures": "mjcbf.viz.figures",
    "film_strip_figure": "mjcbf.viz.figures",
    "ctrl_figure": "mjcbf.viz.figures",
    "q_figure": "mjcbf.viz.figures",
    "torque_figure": "mjcbf.viz.figures",
    "h_figure": "mjcbf.viz.figures",
    "V_figure": "mjcbf.viz.figures",
    "require_rendering": "mjcbf.viz.gl",
}

__all__ = [
    "V_figure",
    "ctrl_figure",
    "film_strip_figure",
    "gl",
    "h_figure",
    "q_figure",
    "recording",
    "render_frames",
    "require_rendering",
    "torque_figure",
    "write_comparison_video",
    "write_figures",
    "write_video",
]


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'mjcbf.viz' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value
