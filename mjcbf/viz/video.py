"""Replay a run with ``mujoco.Renderer`` and write it as an MP4 (headless, real-time playback).

Frames are sampled from the physics steps at the video's frame rate: frame i shows the recorded
state closest to t = i / fps [s], so a run of duration T [s] gives ``round(T * fps)`` frames and
plays in real time. Each frame replays the recorded q, q̇ through ``mj_forward`` on a copy of the
run's model (its own ``MjData``; the run's env is left untouched), draws the end-effector trail
(orange) and an overlay with t, h̃, V and whether the CBF filter acted since the previous frame.

Shadows and multisample anti-aliasing are off by default (about 3 ms per 640x480 frame with
Mesa's llvmpipe); ``quality=True`` turns both on. One renderer is made per run and reused for all
its frames; frames stream into ffmpeg, so a 60 s video never sits in memory.
"""

from __future__ import annotations

import copy
import math
import shutil
from collections.abc import Iterator, Sequence
from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

import mediapy
import mujoco
import numpy as np
from numpy.typing import NDArray
from PIL import Image, ImageDraw, ImageFont
from tqdm import tqdm

from mjcbf.envs.analytic import forward_kinematics
from mjcbf.errors import InvalidParameterError
from mjcbf.viz import gl  # imported first by mjcbf/viz/__init__.py: MUJOCO_GL is already set

if TYPE_CHECKING:
    from mjcbf.simulate import Run

Array = NDArray[np.float64]
Frame = NDArray[np.uint8]

CAMERA = "overview"
"""The model's camera the videos use (looks down -z onto the arm's x-y plane)."""

MIN_SIZE, MAX_SIZE = 16, 4096  # [px] accepted frame width and height (both even)
_QUALITY_SAMPLES = 4  # MSAA samples with quality=True
_QUALITY_SHADOW_SIZE = 4096  # [px] shadow map with quality=True
_TRAIL_RGB = (255, 140, 0)
_TRAIL_WIDTH = 2  # [px]
_FLOOR = "grid_floor"
_FLOOR_RGBA = (0.87, 0.87, 0.87, 1.0)  # the mean of the checker texture's two colours
_GRID_RGBA = np.array([0.62, 0.62, 0.62, 1.0], dtype=np.float32)
_GRID_SPACING = 0.5  # [m] the checker's square size in the asset
_GRID_LINE_WIDTH = 1.5  # [px]
_LINE = int(mujoco.mjtGeom.mjGEOM_LINE)
_ZERO3 = np.zeros(3)
_EYE9 = np.eye(3).ravel()
_TRAIL_SAMPLES_PER_FRAME = 2  # trail vertices per video frame (from the 1 ms trajectory)
_TEXT_RGB = (255, 255, 255)
_ACTING_RGB = (255, 170, 40)
_IDLE_RGB = (190, 190, 190)
_NEGATIVE_RGB = (255, 90, 90)
_PANEL_SHADE = 0.35  # the overlay box keeps this fraction of the image's brightness
_EDGE_RGB = (40, 40, 40)  # line between the two panels of a comparison video
_CRF = 20  # H.264 constant rate factor (lower = better)
_PRESET = "veryfast"  # x264 speed preset


# --- validation -----------------------------------------------------------------------------
def check_frame_size(width: int, height: int) -> tuple[int, int]:
    """Validate a video frame size [px]: integers, even, in [MIN_SIZE, MAX_SIZE].

    Raises:
        InvalidParameterError: A size is odd (H.264 in yuv420p, which players expect, needs even
            sizes), not an integer, or out of range.
    """
    for name, value in (("width", width), ("height", height)):
        if isinstance(value, bool) or not isinstance(value, int | np.integer):
            raise InvalidParameterError(f"{name} must be an integer [px], got {value!r}")
        if not MIN_SIZE <= value <= MAX_SIZE:
            raise InvalidParameterError(
                f"{name} must be in [{MIN_SIZE}, {MAX_SIZE}] [px], got {value}"
            )
        if value % 2:
            raise InvalidParameterError(
                f"{name} must be even (H.264 video in yuv420p needs even frame sizes), "
                f"got {value}; use {value - 1} or {value + 1}"
            )
    return int(width), int(height)


def check_fps(fps: float) -> float:
    """Validate a frame rate [1/s]: a finite number > 0.

    Raises:
        InvalidParameterError: fps is not a finite number > 0.
    """
    try:
        value = float(fps)
    except (TypeError, ValueError):
        raise InvalidParameterError(f"fps must be a finite number > 0 [1/s], got {fps!r}") from None
    if not math.isfinite(value) or value <= 0.0:
        raise InvalidParameterError(f"fps must be a finite number > 0 [1/s], got {fps!r}")
    return value


# --- sampling and projection ------------------------------------------------------------------
def frame_count(run: Run, fps: float) -> int:
    """Number of frames for real-time playback: ``round(duration * fps)``, at least 1."""
    duration = len(run.trajectory["t"]) * run.timestep
    return max(1, round(duration * check_fps(fps)))


def frame_rows(run: Run, fps: float, n_frames: int | None = None) -> NDArray[np.intp]:
    """Trajectory row shown by each frame: the one recorded closest to t = i / fps.

    Row k holds the state at t = (k + 1) dt, so frame i shows row ``round(i / (fps dt)) - 1``,
    clipped to the recorded rows (frame 0 shows row 0, t = dt).

    Args:
        run: The run.
        fps: Frame rate [1/s].
        n_frames: Number of frames; ``frame_count(run, fps)`` when None (a longer video holds the
            last row).

    Returns:
        Row indices. Shape (n_frames,).
    """
    fps = check_fps(fps)
    n = frame_count(run, fps) if n_frames is None else int(n_frames)
    times = np.arange(n) / fps
    rows = np.rint(times / run.timestep).astype(np.intp) - 1
    return np.clip(rows, 0, len(run.trajectory["t"]) - 1)


def project_points(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    points: Array,
    width: int,
    height: int,
    camera: str = CAMERA,
) -> Array:
    """Pixel coordinates of world points seen by a fixed perspective camera of the model.

    Uses ``cam_xpos``, ``cam_xmat`` (valid after ``mj_kinematics``/``mj_forward``) and
    ``cam_fovy``; the camera looks along its -z axis, its y axis is up in the image.

    Args:
        model: The model.
        data: Its data, after kinematics.
        points: World points [m]. Shape (n, 3).
        width: Image width [px].
        height: Image height [px].
        camera: Camera name.

    Returns:
        (column, row) of each point [px], row 0 at the top as in ``Renderer.render()``'s image,
        pixel centres at integer + 0.5. Shape (n, 2). Points behind the camera give NaN.
    """
    cam = model.camera(camera).id
    rotation = data.cam_xmat[cam].reshape(3, 3)
    local = (np.asarray(points, dtype=np.float64) - data.cam_xpos[cam]) @ rotation
    depth = -local[:, 2]
    focal = 0.5 * height / math.tan(math.radians(model.cam_fovy[cam]) / 2.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        column = 0.5 * width + focal * local[:, 0] / depth
        row = 0.5 * height - focal * local[:, 1] / depth
    result = np.stack([column, row], axis=1)
    result[depth <= 0.0] = np.nan
    return result


def tip_positions(run: Run) -> Array:
    """End-effector positions y(q) of every trajectory row (Eq. 19), in the plane z = 0 [m].

    Returns:
        Shape (n_steps, 3).
    """
    q = run.trajectory["q"]
    xy = forward_kinematics(q.T, run.scenario.l1, run.scenario.l2).T
    return np.column_stack([xy, np.zeros(len(xy))])


# --- ffmpeg and fonts -------------------------------------------------------------------------
@cache
def ffmpeg_path() -> str:
    """The ffmpeg mediapy uses: ``ffmpeg`` on PATH, else imageio-ffmpeg's bundled binary."""
    path = shutil.which("ffmpeg")
    if path is None:
        import imageio_ffmpeg

        path = imageio_ffmpeg.get_ffmpeg_exe()
    mediapy.set_ffmpeg(path)
    return path


@cache
def _font(size: int) -> Any:
    """DejaVu Sans (shipped with matplotlib) at ``size`` [px]."""
    import matplotlib

    ttf = Path(matplotlib.get_data_path()) / "fonts" / "ttf" / "DejaVuSans.ttf"
    try:
        return ImageFont.truetype(str(ttf), size)
    except OSError:  # a matplotlib without its fonts: Pillow's default font
        return ImageFont.load_default()


def _run_label(run: Run) -> str:
    return f"{run.scenario.name} · {'filtered (CBF)' if run.config.filtered else 'unfiltered'}"


def _plain_floor(model: mujoco.MjModel) -> list[tuple[Array, Array]]:
    """Make the floor one untextured quad (the textured floor is most of llvmpipe's frame time).

    Returns:
        The (start, end) points [m] of grid lines every ``_GRID_SPACING`` over the floor, to be
        drawn as line geoms just above it.
    """
    floor = model.geom(_FLOOR).id
    half_x, half_y = model.geom_size[floor, :2]
    model.geom_size[floor, 2] = max(half_x, half_y)  # rendering grid spacing = one quad
    model.geom_matid[floor] = -1
    model.geom_rgba[floor] = _FLOOR_RGBA
    model.geom_dataid[floor] = -1
    z = model.geom_pos[floor, 2] + 1e-3
    lines = []
    for x in np.arange(-half_x, half_x + 1e-9, _GRID_SPACING):
        lines.append((np.array([x, -half_y, z]), np.array([x, half_y, z])))
    for y in np.arange(-half_y, half_y + 1e-9, _GRID_SPACING):
        lines.append((np.array([-half_x, y, z]), np.array([half_x, y, z])))
    return lines


# --- the renderer of one run -------------------------------------------------------------------
class _Replay:
    """One mujoco.Renderer and MjData for one run, reused for all its frames."""

    def __init__(self, run: Run, width: int, height: int, quality: bool) -> None:
        gl.require_rendering()
        self.run = run
        self.width, self.height = width, height
        model = copy.deepcopy(run.env.model)  # own visual settings; the run's env is untouched
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, height)
        model.vis.quality.offsamples = _QUALITY_SAMPLES if quality else 0
        self.grid = [] if quality else _plain_floor(model)
        if quality:
            model.vis.quality.shadowsize = _QUALITY_SHADOW_SIZE
            model.light_castshadow[:] = 1
        self.model = model
        self.data = mujoco.MjData(model)
        self.data.mocap_pos[:] = run.env.data.mocap_pos  # obstacle and reference ghost
        self.data.mocap_quat[:] = run.env.data.mocap_quat
        self.camera = model.camera(CAMERA).id
        self.renderer = mujoco.Renderer(model, height=height, width=width)
        self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = bool(quality)
        self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = bool(quality)
        mujoco.mj_forward(model, self.data)
        self.trail = project_points(model, self.data, tip_positions(run), width, height)
        self.text_size, self.title_size = max(11, height // 28), max(12, height // 24)
        self.font, self.title_font = _font(self.text_size), _font(self.title_size)
        self.pad = max(4, height // 80)
        self.line = self.text_size + self.pad // 2
        probe = ImageDraw.Draw(Image.new("RGB", (1, 1)))
        widest = max(
            probe.textlength(_run_label(run), font=self.title_font),
            probe.textlength("CBF filter: acting", font=self.font),
            probe.textlength("h\u0303 = +0.0000 m", font=self.font),
        )
        self.box = (
            min(width, int(widest) + 4 * self.pad),
            min(height, 3 * self.pad + self.title_size + 4 * self.line),
        )
        self._buffer = np.empty((height, width, 3), dtype=np.uint8)
        self._trail_mask = Image.new("L", (width, height), 0)
        self._trail_draw = ImageDraw.Draw(self._trail_mask)
        self._trail_row = -1  # last trajectory row drawn into the trail mask
        self._trail_pixels = np.zeros(0, dtype=np.intp)  # flat indices of the trail's pixels

    def close(self) -> None:
        self.renderer.close()

    def frame(self, row: int, previous_row: int, fps: float) -> Frame:
        """Render trajectory row ``row``; the overlay reports the steps after ``previous_row``."""
        traj = self.run.trajectory
        self.data.qpos[:] = traj["q"][row]
        self.data.qvel[:] = traj["qd"][row]
        mujoco.mj_forward(self.model, self.data)
        self.renderer.update_scene(self.data, camera=self.camera)
        self._add_grid()
        image = self.renderer.render(out=self._buffer)
        self._draw_trail(row, fps)
        image.reshape(-1, 3)[self._trail_pixels] = _TRAIL_RGB
        box_w, box_h = self.box
        box = (image[:box_h, :box_w] * _PANEL_SHADE).astype(np.uint8)
        pil = Image.fromarray(box)
        acted = bool(np.any(traj["active"][previous_row + 1 : row + 1]))
        self._draw_text(ImageDraw.Draw(pil), row, acted)
        image[:box_h, :box_w] = np.asarray(pil)
        return image.copy()

    def _add_grid(self) -> None:
        """Grid lines on the untextured floor (fast mode): appended to the scene's geoms."""
        scene = self.renderer.scene
        for start, end in self.grid:
            if scene.ngeom >= scene.maxgeom:
                return
            geom = scene.geoms[scene.ngeom]
            mujoco.mjv_initGeom(geom, _LINE, _ZERO3, _ZERO3, _EYE9, _GRID_RGBA)
            mujoco.mjv_connector(geom, _LINE, _GRID_LINE_WIDTH, start, end)
            scene.ngeom += 1

    def _draw_trail(self, row: int, fps: float) -> None:
        """Extend the trail to ``row`` (frames come in order; going back redraws it)."""
        if row < self._trail_row:
            self._trail_mask.paste(0, (0, 0, self.width, self.height))
            self._trail_pixels = np.zeros(0, dtype=np.intp)
            self._trail_row = -1
        if row == self._trail_row:
            return
        step = max(1, round(1.0 / (fps * self.run.timestep * _TRAIL_SAMPLES_PER_FRAME)))
        start = max(self._trail_row, 0)
        points = self.trail[np.r_[np.arange(start, row, step), row]]
        points = points[np.all(np.isfinite(points), axis=1)]
        self._trail_row = row
        if len(points) < 2:
            return
        self._trail_draw.line([(x, y) for x, y in points.tolist()], fill=255, width=_TRAIL_WIDTH)
        x0, y0 = np.maximum(np.floor(points.min(axis=0)).astype(int) - _TRAIL_WIDTH, 0)
        x1, y1 = np.ceil(points.max(axis=0)).astype(int) + _TRAIL_WIDTH + 1
        x1, y1 = min(int(x1), self.width), min(int(y1), self.height)
        if x1 <= x0 or y1 <= y0:
            return
        ys, xs = np.nonzero(np.asarray(self._trail_mask.crop((x0, y0, x1, y1))))
        new = (ys + y0) * self.width + (xs + x0)
        self._trail_pixels = np.union1d(self._trail_pixels, new)

    def _draw_text(self, draw: ImageDraw.ImageDraw, row: int, acted: bool) -> None:
        traj = self.run.trajectory
        pad, line = self.pad, self.line
        h, V = float(traj["h"][row]), float(traj["V"][row])
        x, y = pad * 2, pad
        draw.text((x, y), _run_label(self.run), font=self.title_font, fill=_TEXT_RGB)
        y += self.title_size + pad
        draw.text((x, y), f"t = {traj['t'][row]:6.2f} s", font=self.font, fill=_TEXT_RGB)
        y += line
        colour = _NEGATIVE_RGB if h < 0.0 else _TEXT_RGB
        draw.text((x, y), f"h\u0303 = {h:+.4f} m", font=self.font, fill=colour)
        y += line
        colour = _NEGATIVE_RGB if V < 0.0 else _TEXT_RGB
        draw.text((x, y), f"V = {V:+.4f} m", font=self.font, fill=colour)
        y += line
        if not self.run.config.filtered:
            text, colour = "CBF filter: off", _IDLE_RGB
        elif acted:
            text, colour = "CBF filter: acting", _ACTING_RGB
        else:
            text, colour = "CBF filter: idle", _IDLE_RGB
        draw.text((x, y), text, font=self.font, fill=colour)


def _iter_frames(
    runs: Sequence[Run], fps: float, width: int, height: int, quality: bool, progress: bool
) -> Iterator[Frame]:
    """Frames of one run, or of several side by side (same frame times, each its own panel)."""
    fps = check_fps(fps)
    width, height = check_frame_size(width, height)
    n = max(frame_count(run, fps) for run in runs)
    rows = [frame_rows(run, fps, n) for run in runs]
    replays: list[_Replay] = []
    try:
        for run in runs:
            replays.append(_Replay(run, width, height, quality))
        label = " | ".join(_run_label(run) for run in runs)
        for i in tqdm(range(n), desc=f"render {label}", unit="frame", disable=not progress):
            panels = [
                replay.frame(int(r[i]), int(r[i - 1]) if i else -1, fps)
                for replay, r in zip(replays, rows, strict=True)
            ]
            if len(panels) == 1:
                yield panels[0]
                continue
            for panel in panels[1:]:
                panel[:, :2] = _EDGE_RGB
            for panel in panels[:-1]:
                panel[:, -2:] = _EDGE_RGB
            yield np.concatenate(panels, axis=1)
    finally:
        for replay in replays:
            replay.close()


def render_frames(
    run: Run,
    fps: float = 30,
    width: int = 640,
    height: int = 480,
    quality: bool = False,
    progress: bool = True,
) -> Frame:
    """All frames of ``run``'s video (real-time: ``round(duration * fps)`` frames).

    Args:
        run: A run from :func:`mjcbf.simulate.run_scenario`.
        fps: Frame rate [1/s].
        width: Frame width [px], even.
        height: Frame height [px], even.
        quality: Shadows and 4x MSAA (slower); off by default.
        progress: Show a tqdm progress bar.

    Returns:
        RGB frames. Shape (n_frames, height, width, 3), uint8.

    Raises:
        InvalidParameterError: Odd or out-of-range size, or fps not > 0.
        RenderingUnavailableError: No OpenGL context can be made (the message says what to install).
    """
    frames = list(_iter_frames([run], fps, width, height, quality, progress))
    return np.stack(frames)


def _write(frames: Iterator[Frame], path: Path, shape: tuple[int, int], fps: float) -> Path:
    ffmpeg_path()
    path.parent.mkdir(parents=True, exist_ok=True)
    args = ["-preset", _PRESET, "-crf", str(_CRF), "-movflags", "+faststart"]
    with mediapy.VideoWriter(path, shape, fps=fps, codec="h264", ffmpeg_args=args) as writer:
        for frame in frames:
            writer.add_image(frame)
    return path


def write_video(
    run: Run,
    path: str | Path,
    fps: float = 30,
    width: int = 640,
    height: int = 480,
    quality: bool = False,
    progress: bool = True,
) -> Path:
    """Write ``run`` as an H.264 MP4 that plays in real time.

    Args:
        run: A run from :func:`mjcbf.simulate.run_scenario`.
        path: Output file (parent folders are made).
        fps: Frame rate [1/s].
        width: Frame width [px], even.
        height: Frame height [px], even.
        quality: Shadows and 4x MSAA (slower); off by default.
        progress: Show a tqdm progress bar.

    Returns:
        The path written.

    Raises:
        InvalidParameterError: Odd or out-of-range size, or fps not > 0.
        RenderingUnavailableError: No OpenGL context can be made (the message says what to install).
    """
    fps = check_fps(fps)
    width, height = check_frame_size(width, height)
    frames = _iter_frames([run], fps, width, height, quality, progress)
    return _write(frames, Path(path), (height, width), fps)


def write_comparison_video(
    run_unfiltered: Run,
    run_filtered: Run,
    path: str | Path,
    fps: float = 30,
    width: int = 640,
    height: int = 480,
    quality: bool = False,
    progress: bool = True,
) -> Path:
    """Write two runs side by side (left | right, each panel labelled) as one MP4.

    The frame is ``2 * width`` x ``height``; both panels show the same time. If the runs differ
    in duration, the video lasts as long as the longer one and the shorter holds its last frame.

    Args:
        run_unfiltered: Left panel (normally the run without the filter).
        run_filtered: Right panel (normally the run with the filter).
        path: Output file (parent folders are made).
        fps: Frame rate [1/s].
        width: Width of each panel [px], even.
        height: Frame height [px], even.
        quality: Shadows and 4x MSAA (slower); off by default.
        progress: Show a tqdm progress bar.

    Returns:
        The path written.

    Raises:
        InvalidParameterError: Odd or out-of-range size, or fps not > 0.
        RenderingUnavailableError: No OpenGL context can be made (the message says what to install).
    """
    fps = check_fps(fps)
    width, height = check_frame_size(width, height)
    frames = _iter_frames([run_unfiltered, run_filtered], fps, width, height, quality, progress)
    return _write(frames, Path(path), (height, 2 * width), fps)
