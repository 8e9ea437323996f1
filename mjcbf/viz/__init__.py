"""Headless rendering (MP4) and the paper's figures."""

from mjcbf.viz import gl as gl  # first: sets MUJOCO_GL before anything below imports mujoco
