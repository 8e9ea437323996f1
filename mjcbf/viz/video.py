"""Replay a run with ``mujoco.Renderer`` and write it as an MP4 (headless, real-time playback).

Frames are sampled from the physics steps at the video's frame rate: frame i shows the recorded
state closest to t = i / fps [s], so a run of duration T [s] gives ``round(T * fps)`` frames and
plays in real time. Each frame replays the recorded qpos, qvel and mocap poses through
``mj_forward`` on a copy of the run's model (its own ``MjData``; the run's env is left untouched)
and draws an overlay with t, h̃, V and whether the CBF filter acted since the previous frame. A
paper run (:func:`mjcbf.simulate.run_scenario`) adds the end-effector trail (orange); an env run
(:func:`mjcbf.simulate.run_env`, any robot) adds the nearest robot–obstacle pair's witness
segment (yellow, red while V < 0), seen through the env's camera if the model has it, else
MuJoCo's free camera. Both go through one :class:`Recording` and one replay.

Speed (Mesa llvmpipe, no GPU): the default mode turns shadows and multisample anti-aliasing off,
draws the floor as one untextured quad with grid lines and tessellates spheres and capsules
coarser, and sizes the offscreen buffer to the frame: about 3.5 ms of CPU for GL and 1.5 ms for
the overlay per 640x480 panel (measured on 2 cores shared with other work), plus about 4 ms of
ffmpeg per side-by-side frame (x264 ``ultrafast``; most of it is the conversion of RGB to YUV
4:2:0). ``quality=True`` turns MSAA (4x) and the shadow flag on and keeps the textured floor and
MuJoCo's tessellation: about 50 ms of CPU per frame. (The arm's asset has no shadow-casting
light; making its overhead light cast shadows washes the floor out to white.) One renderer is
made per model and reused for all frames, by both panels of a comparison of one model's runs;
each frame is drawn into one reused array and streams into ffmpeg, so a 60 s video never sits
in memory (:func:`render_frames` does hold all frames: use it for short runs).
"""

from __future__ import annotations

import contextlib
import copy
import math
import shutil
import unicodedata
from collections.abc import Generator, Sequence
from dataclasses import dataclass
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
from mjcbf.validate import positive
from mjcbf.viz import gl  # imported first by mjcbf/viz/__init__.py: MUJOCO_GL is already set

if TYPE_CHECKING:
    from mjcbf.simulate import AnyRun, Run

Array = NDArray[np.float64]
Frame = NDArray[np.uint8]

CAMERA = "overview"
"""The model's camera the videos use (looks down -z onto the arm's x-y plane)."""

MIN_SIZE, MAX_SIZE = 16, 4096  # [px] accepted frame width and height (both even)
_QUALITY_SAMPLES = 4  # MSAA samples with quality=True
_TRAIL_RGB = (255, 140, 0)
_GHOSTS = ("reference_link1", "reference_link2")  # mocap bodies of the green reference arm
_GHOST_DROP = 0.06  # [m] drawn this far below the arm (no z-fighting with its links)
_TRAIL_WIDTH = 2  # [px]
_FLOOR = "grid_floor"
_FLOOR_RGBA = (0.6, 0.6, 0.6, 1.0)  # lit to about the checker texture's light grey
_FLOOR_SPECULAR = 0.1  # no bright spot on the untextured floor
_GRID_RGBA = np.array([0.62, 0.62, 0.62, 1.0], dtype=np.float32)
_GRID_SPACING = 0.5  # [m] the checker's square size in the asset
_GRID_LINE_WIDTH = 1.5  # [px]
_LINE = int(mujoco.mjtGeom.mjGEOM_LINE)
_CAPSULE = int(mujoco.mjtGeom.mjGEOM_CAPSULE)
_SPHERE = int(mujoco.mjtGeom.mjGEOM_SPHERE)
_WITNESS_RGBA = np.array([1.0, 0.85, 0.1, 1.0], dtype=np.float32)  # the nearest pair's segment
_WITNESS_UNSAFE_RGBA = np.array([1.0, 0.05, 0.05, 1.0], dtype=np.float32)  # ... when V < 0
_WITNESS_RADIUS = 0.004  # capsule radius of the witness segment, times the model's extent
_WITNESS_BALL = 2.0  # radius of the balls at its ends, in capsule radii
_ZERO3 = np.zeros(3)
_EYE9 = np.eye(3).ravel()
_TRAIL_SAMPLES_PER_FRAME = 2  # trail vertices per video frame (from the 1 ms trajectory)
_TEXT_RGB = (255, 255, 255)
_ACTING_RGB = (255, 170, 40)
_IDLE_RGB = (190, 190, 190)
_NEGATIVE_RGB = (255, 90, 90)
_PANEL_SHADE = 0.35  # the overlay box keeps this fraction of the image's brightness
_EDGE_RGB = (40, 40, 40)  # line between the two panels of a comparison video
_FAST_SLICES, _FAST_STACKS = 12, 6  # tessellation of builtin geoms with quality=False
_SAME_POSE = 1e-5  # [rad] a pose closer than this to the last rendered one reuses its image
_MAX_CACHED_LINES = 64
_CRF = 20  # H.264 constant rate factor (lower = better)
_PRESET = "ultrafast"  # x264 speed preset: 40 % less encoder time than veryfast, 3x the bytes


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
    return positive("fps", fps, "[1/s]")


# --- sampling and projection ------------------------------------------------------------------
def frame_count(run: AnyRun, fps: float) -> int:
    """Number of frames for real-time playback: ``round(duration * fps)``, at least 1."""
    duration = len(run.trajectory["t"]) * run.timestep
    return max(1, round(duration * check_fps(fps)))


def frame_rows(run: AnyRun, fps: float, n_frames: int | None = None) -> NDArray[np.intp]:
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


def _label(name: str, filtered: bool) -> str:
    return f"{name} · {'filtered (CBF)' if filtered else 'unfiltered'}"


def _plain_floor(model: mujoco.MjModel) -> None:
    """Make the floor one untextured quad: the textured floor is most of llvmpipe's frame time.

    (The asset's lights saturate the checker texture to white anyway; the grid lines stay.)
    """
    floor = model.geom(_FLOOR).id
    model.geom_size[floor, 2] = max(model.geom_size[floor, :2])  # rendering grid = one quad
    material = model.geom_matid[floor]
    if material >= 0:  # keep the material (used by the floor only), drop its texture
        model.mat_texid[material] = -1
        model.mat_rgba[material] = _FLOOR_RGBA
        model.mat_specular[material] = _FLOOR_SPECULAR
    else:
        model.geom_rgba[floor] = _FLOOR_RGBA


def _grid_lines(model: mujoco.MjModel) -> list[tuple[Array, Array]]:
    """(start, end) [m] of lines every ``_GRID_SPACING`` over the floor, drawn just above it."""
    floor = model.geom(_FLOOR).id
    half_x, half_y = model.geom_size[floor, :2]
    z = model.geom_pos[floor, 2] + 1e-3
    lines = []
    for x in np.arange(-half_x, half_x + 1e-9, _GRID_SPACING):
        lines.append((np.array([x, -half_y, z]), np.array([x, half_y, z])))
    for y in np.arange(-half_y, half_y + 1e-9, _GRID_SPACING):
        lines.append((np.array([-half_x, y, z]), np.array([half_x, y, z])))
    return lines


class _Text:
    """Short strings drawn from cached glyph masks: FreeType rasterizes each glyph once.

    PIL rasterizes every glyph at every ``draw.text``; for the overlay (5 lines, 30 frames per
    second) that is a sixth of the frame time. Glyphs are placed by their advance widths
    (no kerning: at most a pixel off for these strings).
    """

    def __init__(self, font: Any, size: int) -> None:
        self.font = font
        self.height = math.ceil(size * 1.35)  # ascent + descent of DejaVu Sans
        self._pad = max(2, size // 4)  # room for glyphs that overhang their advance
        self._glyphs: dict[str, tuple[NDArray[np.float32], float]] = {}
        self._lines: dict[str, NDArray[np.float32]] = {}  # the static lines, mostly

    def _glyph(self, cluster: str) -> tuple[NDArray[np.float32], float]:
        glyph = self._glyphs.get(cluster)
        if glyph is None:
            advance = float(self.font.getlength(cluster))
            image = Image.new("L", (math.ceil(advance) + 2 * self._pad, self.height), 0)
            ImageDraw.Draw(image).text((self._pad, 0), cluster, font=self.font, fill=255)
            glyph = (np.asarray(image, dtype=np.float32) / 255.0, advance)
            self._glyphs[cluster] = glyph
        return glyph

    def _line(self, text: str) -> NDArray[np.float32]:
        """Coverage of ``text`` in [0, 1]. Shape (height, width)."""
        alpha = self._lines.get(text)
        if alpha is not None:
            return alpha
        clusters: list[str] = []
        for char in text:  # a combining mark (e.g. the tilde of h̃) joins the character before
            if clusters and unicodedata.combining(char):
                clusters[-1] += char
            else:
                clusters.append(char)
        glyphs = [self._glyph(cluster) for cluster in clusters]
        width = math.ceil(sum(advance for _, advance in glyphs)) + 2 * self._pad
        alpha = np.zeros((self.height, width), dtype=np.float32)
        pen = 0.0
        for mask, advance in glyphs:
            left = round(pen)
            region = alpha[:, left : left + mask.shape[1]]
            np.maximum(region, mask[:, : region.shape[1]], out=region)
            pen += advance
        if len(self._lines) >= _MAX_CACHED_LINES:
            self._lines.clear()
        self._lines[text] = alpha
        return alpha

    def draw(self, box: Frame, x: int, y: int, text: str, rgb: tuple[int, int, int]) -> None:
        """Blend ``text`` in colour ``rgb`` into ``box`` with its top-left corner at (x, y) [px]."""
        alpha = self._line(text)
        width = alpha.shape[1]
        x0 = x - self._pad
        top, left = max(y, 0), max(x0, 0)
        bottom, right = min(y + self.height, box.shape[0]), min(x0 + width, box.shape[1])
        if bottom <= top or right <= left:
            return
        a = alpha[top - y : bottom - y, left - x0 : right - x0, None]
        target = box[top:bottom, left:right]
        target[:] = target * (1.0 - a) + np.asarray(rgb, dtype=np.float32) * a


class _PixelSet:
    """A growing set of an image's pixels, each held once: adding costs what is added, not the
    size of the set (the trail's ``np.union1d`` re-sorted every pixel of it at every frame).

    Attributes:
        rows, columns: The pixels held, in the order added [px]. Shapes (n,), (n,).
    """

    def __init__(self, height: int, width: int) -> None:
        self._held = np.zeros((height, width), dtype=bool)
        self.rows = np.zeros(0, dtype=np.intp)
        self.columns = np.zeros(0, dtype=np.intp)

    def add(self, rows: NDArray[np.intp], columns: NDArray[np.intp]) -> None:
        """Add the pixels (``rows[i]``, ``columns[i]``), each given once (e.g. by ``np.nonzero``);
        those already held are skipped."""
        new = ~self._held[rows, columns]
        rows, columns = rows[new], columns[new]
        self._held[rows, columns] = True
        self.rows = np.concatenate([self.rows, rows])
        self.columns = np.concatenate([self.columns, columns])

    def clear(self) -> None:
        """Hold no pixel."""
        self._held[:] = False
        self.rows, self.columns = self.rows[:0], self.columns[:0]


# --- what a replay draws ------------------------------------------------------------------------
@dataclass(frozen=True)
class Recording:
    """What a replay draws for one run, one row per recorded physics step, from either kind of
    run (:func:`recording`): the pose from the recorded ``qpos`` and mocap poses, the overlay from
    t, h̃, V and ``active``, and optionally a trail and the nearest pair's witness segment.

    Attributes:
        model: The run's model (copied by the replay, never changed).
        qpos, qvel: Shapes (n, nq), (n, nv).
        mocap_pos, mocap_quat: Mocap body poses per row. Shapes (n, nmocap, 3), (n, nmocap, 4).
        t, h, V, active: Per row [s], [m], [m], bool. Shapes (n,).
        timestep: Physics step [s] between rows.
        label: The panel's title.
        filtered: Whether a CBF filter ran (else the overlay says "off").
        trail: World points [m] traced in orange (the paper's tip), or None. Shape (n, 3).
        fromto: Witness segment [m] drawn per row (NaN: none), or None. Shape (n, 6).
        camera: The model's camera to look through; None: MuJoCo's free camera on the model.
        free_camera: Attribute overrides of the free camera (distance, azimuth, elevation,
            lookat), e.g. a Gymnasium env's ``default_camera_config``.
    """

    model: mujoco.MjModel
    qpos: Array
    qvel: Array
    mocap_pos: Array
    mocap_quat: Array
    t: Array
    h: Array
    V: Array
    active: NDArray[np.bool_]
    timestep: float
    label: str
    filtered: bool
    trail: Array | None = None
    fromto: Array | None = None
    camera: str | None = CAMERA
    free_camera: dict[str, Any] | None = None


def _has(model: mujoco.MjModel, obj: mujoco.mjtObj, name: str) -> bool:
    return mujoco.mj_name2id(model, obj, name) >= 0


def recording(run: AnyRun) -> Recording:
    """The replay of ``run``: a paper run (``q``, ``qd``; the mocap bodies where the env left them,
    the reference ghost dropped below the arm; the tip's trail) or an env run (its recorded
    ``qpos``, ``qvel``, mocap poses and witness segments; the env's camera if the model has it,
    else the free camera)."""
    from mjcbf.simulate import EnvRun

    traj = run.trajectory
    n = len(traj["t"])
    model, data = run.env.model, run.env.data
    common = {
        "model": model,
        "t": traj["t"],
        "h": traj["h"],
        "V": traj["V"],
        "active": traj["active"],
        "timestep": float(run.timestep),
        "filtered": bool(run.config.filtered),
    }
    if isinstance(run, EnvRun):
        name = getattr(run.env, "camera_name", None)
        camera = next(
            (c for c in (name, CAMERA) if c and _has(model, mujoco.mjtObj.mjOBJ_CAMERA, c)), None
        )
        renderer = getattr(run.env, "mujoco_renderer", None)
        config = getattr(renderer, "default_cam_config", None)
        return Recording(
            qpos=traj["qpos"],
            qvel=traj["qvel"],
            mocap_pos=traj["mocap_pos"],
            mocap_quat=traj["mocap_quat"],
            label=_label(run.name, run.config.filtered),
            fromto=traj["fromto"],
            camera=camera,
            free_camera=dict(config) if isinstance(config, dict) else None,
            **common,
        )
    mocap_pos = np.array(data.mocap_pos)  # obstacle and reference ghost
    for name in _GHOSTS:  # below the arm's links, which lie in the same plane z = 0
        if _has(model, mujoco.mjtObj.mjOBJ_BODY, name):
            mocap = model.body(name).mocapid[0]
            if mocap >= 0:
                mocap_pos[mocap, 2] -= _GHOST_DROP
    return Recording(
        qpos=traj["q"],
        qvel=traj["qd"],
        mocap_pos=np.broadcast_to(mocap_pos, (n, *mocap_pos.shape)),
        mocap_quat=np.broadcast_to(data.mocap_quat, (n, *data.mocap_quat.shape)),
        label=_label(run.name, run.config.filtered),
        trail=tip_positions(run),
        **common,
    )


# --- the renderers ------------------------------------------------------------------------------
class _Canvas:
    """One mujoco.Renderer and the copy of a model that it draws, with the video's visual
    settings; the panels of one model share it (:func:`_canvases`).

    The renderer (made last in the constructor) holds a GL context and its buffers until
    :meth:`close`; use the canvas as a context manager.
    """

    def __init__(self, model: mujoco.MjModel, width: int, height: int, quality: bool) -> None:
        gl.require_rendering()
        self.width, self.height = width, height
        model = copy.deepcopy(model)  # own visual settings; the run's env is untouched
        # The offscreen buffer is exactly the frame: every render clears and reads all of it, so
        # the paper arm's 1920x1080 buffer made a 640x480 frame about 1.5x slower in llvmpipe.
        model.vis.global_.offwidth, model.vis.global_.offheight = width, height
        model.vis.quality.offsamples = _QUALITY_SAMPLES if quality else 0
        has_floor = _has(model, mujoco.mjtObj.mjOBJ_GEOM, _FLOOR)
        self.grid = _grid_lines(model) if has_floor else []
        if not quality:  # plain floor, coarser spheres and capsules: ~2x faster in llvmpipe
            if has_floor:
                _plain_floor(model)
            model.vis.quality.numslices = min(model.vis.quality.numslices, _FAST_SLICES)
            model.vis.quality.numstacks = min(model.vis.quality.numstacks, _FAST_STACKS)
        self.model = model
        # last, so that nothing above can fail with a GL context made and not yet closed
        self.renderer = mujoco.Renderer(model, height=height, width=width)
        self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = bool(quality)
        self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = bool(quality)
        self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = False  # the model has none

    def close(self) -> None:
        """Free the renderer's GL context and buffers (idempotent)."""
        self.renderer.close()

    def __enter__(self) -> _Canvas:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _model_bytes(model: mujoco.MjModel) -> NDArray[np.uint8]:
    """``model`` as ``mj_saveModel`` writes it: equal models, equal bytes."""
    buffer = np.empty(mujoco.mj_sizeModel(model), dtype=np.uint8)
    mujoco.mj_saveModel(model, None, buffer)
    return buffer


def _canvases(
    models: Sequence[mujoco.MjModel],
    width: int,
    height: int,
    quality: bool,
    stack: contextlib.ExitStack,
) -> list[_Canvas]:
    """A canvas for each model, one for equal models (the two runs of a comparison), each
    entered in ``stack``: one renderer drawing both panels spares llvmpipe a switch of GL
    context and framebuffer per panel, about 0.8 ms of the 4 ms of a 640x480 panel."""
    made: list[tuple[NDArray[np.uint8], _Canvas]] = []
    canvases = []
    for model in models:
        key = _model_bytes(model)
        canvas = next((c for k, c in made if np.array_equal(k, key)), None)
        if canvas is None:
            canvas = stack.enter_context(_Canvas(model, width, height, quality))
            made.append((key, canvas))
        canvases.append(canvas)
    return canvases


class _Replay:
    """The MjData, camera, trail and overlay of one recording, drawn through a canvas (whose
    renderer it may share with other replays) at every frame."""

    def __init__(self, rec: Recording, canvas: _Canvas) -> None:
        self.rec = rec
        width, height = self.width, self.height = canvas.width, canvas.height
        model = self.model = canvas.model
        self.renderer, self.grid = canvas.renderer, canvas.grid
        self.data = mujoco.MjData(model)
        self.data.mocap_pos[:] = rec.mocap_pos[0]
        self.data.mocap_quat[:] = rec.mocap_quat[0]
        self.camera: int | mujoco.MjvCamera
        if rec.camera is not None:
            self.camera = model.camera(rec.camera).id
        else:
            self.camera = mujoco.MjvCamera()
            mujoco.mjv_defaultFreeCamera(model, self.camera)
            for key, value in (rec.free_camera or {}).items():
                if key in ("distance", "azimuth", "elevation"):
                    setattr(self.camera, key, value)
                elif key == "lookat":
                    self.camera.lookat[:] = value
        mujoco.mj_forward(model, self.data)
        self.trail = (
            None
            if rec.trail is None or rec.camera is None
            else project_points(model, self.data, rec.trail, width, height, rec.camera)
        )
        self.witness_radius = _WITNESS_RADIUS * float(model.stat.extent)
        self.text_size, self.title_size = max(11, height // 28), max(12, height // 24)
        self.font, self.title_font = _font(self.text_size), _font(self.title_size)
        self.text = _Text(self.font, self.text_size)
        self.title = _Text(self.title_font, self.title_size)
        self.pad = max(4, height // 80)
        self.line = self.text_size + self.pad // 2
        probe = ImageDraw.Draw(Image.new("RGB", (1, 1)))
        widest = max(
            probe.textlength(rec.label, font=self.title_font),
            probe.textlength("CBF filter: acting", font=self.font),
            probe.textlength("h\u0303 = +0.0000 m", font=self.font),
        )
        self.box = (
            min(width, int(widest) + 4 * self.pad),
            min(height, 3 * self.pad + self.title_size + 4 * self.line),
        )
        self._scene_image = np.empty((height, width, 3), dtype=np.uint8)  # last MuJoCo render
        self._rendered_row: int | None = None  # the row whose pose it shows
        self._trail_mask = Image.new("L", (width, height), 0)
        self._trail_draw = ImageDraw.Draw(self._trail_mask)
        self._trail_row = -1  # last trajectory row drawn into the trail mask
        self._trail = _PixelSet(height, width)  # the pixels the trail mask has set

    def _same_pose(self, row: int) -> bool:
        """Row ``row`` shows what the last rendered row shows (q within ``_SAME_POSE``, the same
        mocap poses): its image is reused."""
        last, rec = self._rendered_row, self.rec
        if last is None:
            return False
        if np.max(np.abs(rec.qpos[row] - rec.qpos[last]), initial=0.0) > _SAME_POSE:
            return False
        return np.array_equal(rec.mocap_pos[row], rec.mocap_pos[last]) and np.array_equal(
            rec.mocap_quat[row], rec.mocap_quat[last]
        )

    def frame(self, row: int, previous_row: int, fps: float, out: Frame) -> None:
        """Draw row ``row`` into ``out`` (shape (height, width, 3), uint8, any strides: e.g. a
        panel of a side-by-side frame); the overlay reports the steps after ``previous_row``."""
        rec = self.rec
        if not self._same_pose(row):
            self.data.qpos[:] = rec.qpos[row]
            self.data.qvel[:] = rec.qvel[row]
            self.data.mocap_pos[:] = rec.mocap_pos[row]
            self.data.mocap_quat[:] = rec.mocap_quat[row]
            mujoco.mj_forward(self.model, self.data)
            self.renderer.update_scene(self.data, camera=self.camera)
            self._add_grid()
            self._add_witness(row)
            self.renderer.render(out=self._scene_image)
            self._rendered_row = row
        np.copyto(out, self._scene_image)
        if self.trail is not None:
            self._draw_trail(row, fps)
            out[self._trail.rows, self._trail.columns] = _TRAIL_RGB
        box_w, box_h = self.box
        box = out[:box_h, :box_w]
        np.multiply(box, _PANEL_SHADE, out=box, casting="unsafe")  # = box[:] = box * shade
        acted = bool(np.any(rec.active[previous_row + 1 : row + 1]))
        self._draw_text(box, row, acted)

    def _add_grid(self) -> None:
        """Grid lines on the floor, appended to the scene's geoms."""
        scene = self.renderer.scene
        for start, end in self.grid:
            if scene.ngeom >= scene.maxgeom:
                return
            geom = scene.geoms[scene.ngeom]
            mujoco.mjv_initGeom(geom, _LINE, _ZERO3, _ZERO3, _EYE9, _GRID_RGBA)
            mujoco.mjv_connector(geom, _LINE, _GRID_LINE_WIDTH, start, end)
            scene.ngeom += 1

    def _add_witness(self, row: int) -> None:
        """The nearest pair's witness segment as a capsule with a ball at each end (red when
        V < 0, where it spans the overlap), appended to the scene's geoms."""
        if self.rec.fromto is None:
            return
        fromto = self.rec.fromto[row]
        scene = self.renderer.scene
        if not np.all(np.isfinite(fromto)) or scene.ngeom + 3 > scene.maxgeom:
            return
        rgba = _WITNESS_UNSAFE_RGBA if self.rec.V[row] < 0.0 else _WITNESS_RGBA
        radius = self.witness_radius
        start, end = fromto[:3], fromto[3:]
        geom = scene.geoms[scene.ngeom]
        mujoco.mjv_initGeom(geom, _CAPSULE, _ZERO3, _ZERO3, _EYE9, rgba)
        mujoco.mjv_connector(geom, _CAPSULE, radius, start, end)
        scene.ngeom += 1
        size = np.full(3, _WITNESS_BALL * radius)
        for point in (start, end):
            geom = scene.geoms[scene.ngeom]
            mujoco.mjv_initGeom(geom, _SPHERE, size, point, _EYE9, rgba)
            scene.ngeom += 1

    def _draw_trail(self, row: int, fps: float) -> None:
        """Extend the trail to ``row`` (frames come in order; going back redraws it)."""
        assert self.trail is not None
        if row < self._trail_row:
            self._trail_mask.paste(0, (0, 0, self.width, self.height))
            self._trail.clear()
            self._trail_row = -1
        if row == self._trail_row:
            return
        step = max(1, round(1.0 / (fps * self.rec.timestep * _TRAIL_SAMPLES_PER_FRAME)))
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
        self._trail.add(ys + y0, xs + x0)

    def _draw_text(self, box: Frame, row: int, acted: bool) -> None:
        rec = self.rec
        pad, line, text = self.pad, self.line, self.text
        h, V = float(rec.h[row]), float(rec.V[row])
        x, y = pad * 2, pad
        self.title.draw(box, x, y, rec.label, _TEXT_RGB)
        y += self.title_size + pad
        text.draw(box, x, y, f"t = {rec.t[row]:6.2f} s", _TEXT_RGB)
        y += line
        text.draw(box, x, y, f"h\u0303 = {h:+.4f} m", _NEGATIVE_RGB if h < 0.0 else _TEXT_RGB)
        y += line
        text.draw(box, x, y, f"V = {V:+.4f} m", _NEGATIVE_RGB if V < 0.0 else _TEXT_RGB)
        y += line
        if not rec.filtered:
            text.draw(box, x, y, "CBF filter: off", _IDLE_RGB)
        elif acted:
            text.draw(box, x, y, "CBF filter: acting", _ACTING_RGB)
        else:
            text.draw(box, x, y, "CBF filter: idle", _IDLE_RGB)


def _iter_frames(
    runs: Sequence[AnyRun], fps: float, width: int, height: int, quality: bool, progress: bool
) -> Generator[Frame, None, None]:
    """Frames of one run, or of several side by side (same frame times, each its own panel).

    Every frame is drawn into the same array, yielded each time (shape (height, width * number
    of runs, 3)): it holds its frame until the next one is asked for, so a consumer that keeps
    frames copies them (:func:`render_frames`). The renderers are made at the first frame and
    closed when the generator ends, fails or is closed (``close()``: a consumer that stops early
    should close it, as :func:`_write` does).
    """
    fps = check_fps(fps)
    width, height = check_frame_size(width, height)
    n = max(frame_count(run, fps) for run in runs)
    rows = [frame_rows(run, fps, n) for run in runs]
    recordings = [recording(run) for run in runs]
    image = np.empty((height, width * len(runs), 3), dtype=np.uint8)
    panels = [image[:, k * width : (k + 1) * width] for k in range(len(runs))]
    with contextlib.ExitStack() as stack:
        canvases = _canvases([rec.model for rec in recordings], width, height, quality, stack)
        replays = [_Replay(rec, canvas) for rec, canvas in zip(recordings, canvases, strict=True)]
        label = " | ".join(rec.label for rec in recordings)
        for i in tqdm(range(n), desc=f"render {label}", unit="frame", disable=not progress):
            for replay, r, panel in zip(replays, rows, panels, strict=True):
                replay.frame(int(r[i]), int(r[i - 1]) if i else -1, fps, panel)
            for panel in panels[1:]:
                panel[:, :2] = _EDGE_RGB
            for panel in panels[:-1]:
                panel[:, -2:] = _EDGE_RGB
            yield image


def render_frames(
    run: AnyRun,
    fps: float = 30,
    width: int = 640,
    height: int = 480,
    quality: bool = False,
    progress: bool = True,
) -> Frame:
    """All frames of ``run``'s video (real-time: ``round(duration * fps)`` frames).

    Args:
        run: A run from :func:`mjcbf.simulate.run_scenario` or :func:`mjcbf.simulate.run_env`.
        fps: Frame rate [1/s].
        width: Frame width [px], even.
        height: Frame height [px], even.
        quality: 4x MSAA, the shadow flag, textured floor (about 6x slower); off by default.
        progress: Show a tqdm progress bar.

    Returns:
        RGB frames. Shape (n_frames, height, width, 3), uint8. A 60 s run at 30 fps and
        640x480 is 1.7 GB: prefer :func:`write_video` for long runs.

    Raises:
        InvalidParameterError: Odd or out-of-range size, or fps not > 0.
        RenderingUnavailableError: No OpenGL context can be made (the message says what to install).
    """
    frames = [frame.copy() for frame in _iter_frames([run], fps, width, height, quality, progress)]
    return np.stack(frames)


def _write(
    frames: Generator[Frame, None, None], path: Path, shape: tuple[int, int], fps: float
) -> Path:
    """Encode ``frames`` into ``path``; ``frames`` is closed (its renderers with it) however this
    ends, also when the encoder fails mid-way."""
    with contextlib.closing(frames):
        ffmpeg_path()
        path.parent.mkdir(parents=True, exist_ok=True)
        args = ["-preset", _PRESET, "-crf", str(_CRF), "-movflags", "+faststart"]
        with mediapy.VideoWriter(path, shape, fps=fps, codec="h264", ffmpeg_args=args) as writer:
            for frame in frames:
                writer.add_image(frame)
    return path


def write_video(
    run: AnyRun,
    path: str | Path,
    fps: float = 30,
    width: int = 640,
    height: int = 480,
    quality: bool = False,
    progress: bool = True,
) -> Path:
    """Write ``run`` as an H.264 MP4 that plays in real time.

    Args:
        run: A run from :func:`mjcbf.simulate.run_scenario` or :func:`mjcbf.simulate.run_env`.
        path: Output file (parent folders are made).
        fps: Frame rate [1/s].
        width: Frame width [px], even.
        height: Frame height [px], even.
        quality: 4x MSAA, the shadow flag, textured floor (about 6x slower); off by default.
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
    run_unfiltered: AnyRun,
    run_filtered: AnyRun,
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
        quality: 4x MSAA, the shadow flag, textured floor (about 6x slower); off by default.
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
