"""mjcbf.viz: headless GL selection, MP4 videos and the paper's figures.

Render tests need an OpenGL context: they skip, with the reason, only when no headless backend
(EGL, OSMesa) can make one, and fail if one works in a fresh process but not in this one.
"""

from __future__ import annotations

import contextlib
import gc
import math
import os
import re
import stat
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import mediapy
import mujoco
import numpy as np
import pytest
from matplotlib.lines import Line2D
from PIL import Image

from mjcbf.envs.two_link_arm import TwoLinkArmEnv
from mjcbf.errors import InvalidParameterError, RenderingUnavailableError
from mjcbf.simulate import Run, RunConfig, run_scenario
from mjcbf.viz import figures, gl, video

FPS = 30
# 6 s of the paper set-up holds the first approach: without the filter the tip enters the
# obstacle (V < 0 near t = 4.5 s); with it, the filter acts and h̃ stays >= 0.
DURATION = 6.0
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
ENV_WITHOUT_DISPLAY = {
    k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "MUJOCO_GL")
}


@pytest.fixture(scope="module")
def paper_runs() -> dict[bool, Run]:
    """The paper scenario for DURATION s, without (False) and with (True) the filter."""
    return {
        filtered: run_scenario(
            RunConfig(scenario="paper", filtered=filtered, duration=DURATION), progress=False
        )
        for filtered in (False, True)
    }


@pytest.fixture(scope="module")
def rendering() -> str:
    """The GL backend in use; skip only if no headless backend can start anywhere."""
    problem = gl.rendering_problem()
    if problem is None:
        return gl.require_rendering()
    working = [name for name in gl.HEADLESS_BACKENDS if gl.probe_backend(name) is None]
    if working:
        pytest.fail(f"MUJOCO_GL={working[0]} works in a fresh process, but here: {problem}")
    pytest.skip(f"no headless OpenGL backend can make a context: {problem}")


def _ffmpeg_major(path: str) -> int:
    banner = subprocess.run([path, "-version"], capture_output=True, text=True, check=True).stdout
    match = re.search(r"ffmpeg version n?(\d+)", banner)
    return int(match.group(1)) if match else 0


@pytest.fixture(scope="module")
def read_video(tmp_path_factory: pytest.TempPathFactory) -> Callable[[Path], np.ndarray]:
    """mediapy.read_video; for ffmpeg >= 9 through a shim that renames ``-vsync``.

    mediapy 1.2.7 passes ``-vsync``, which ffmpeg 9 removed (google/mediapy#88); imageio-ffmpeg
    0.8 bundles ffmpeg 9. ``-fps_mode`` is the same option (ffmpeg >= 5.1).
    """
    real = video.ffmpeg_path()
    if _ffmpeg_major(real) < 9:
        return mediapy.read_video
    shim = tmp_path_factory.mktemp("ffmpeg") / "ffmpeg"
    shim.write_text(
        "#!/bin/sh\n"
        'for a do shift; if [ "$a" = "-vsync" ]; then set -- "$@" -fps_mode; '
        'else set -- "$@" "$a"; fi; done\n'
        f'exec "{real}" "$@"\n'
    )
    shim.chmod(shim.stat().st_mode | stat.S_IXUSR)

    def read(path: Path) -> np.ndarray:
        mediapy.set_ffmpeg(str(shim))
        try:
            return mediapy.read_video(path)
        finally:
            mediapy.set_ffmpeg(real)

    return read


def _project(model: mujoco.MjModel, data: mujoco.MjData, point: np.ndarray, w: int, h: int):
    """Pinhole projection with the overview camera's pose and fovy (independent of video.py)."""
    cam = model.camera("overview").id
    x_cam, y_cam, z_cam = data.cam_xmat[cam].reshape(3, 3).T @ (point - data.cam_xpos[cam])
    focal = (h / 2) / math.tan(math.radians(model.cam_fovy[cam]) / 2)
    return w / 2 + focal * x_cam / -z_cam, h / 2 - focal * y_cam / -z_cam


# --- GL backend ---------------------------------------------------------------------------------
def test_backend_in_use_is_headless(rendering: str) -> None:
    assert rendering in gl.VALID_BACKENDS
    if gl.CHOICE.source == "auto":
        assert rendering in gl.HEADLESS_BACKENDS and gl.active_backend() == rendering


def test_backend_that_cannot_start_names_the_fix() -> None:
    script = (
        "from mjcbf.errors import RenderingUnavailableError\n"
        "from mjcbf.simulate import RunConfig, run_scenario\n"
        "from mjcbf.viz import render_frames\n"
        "run = run_scenario(RunConfig(duration=0.01), progress=False)\n"
        "try:\n"
        "    render_frames(run, progress=False)\n"
        "except RenderingUnavailableError as err:\n"
        "    print('RAISED', err)\n"
    )
    env = {**ENV_WITHOUT_DISPLAY, "MUJOCO_GL": "glx"}
    done = subprocess.run(
        [sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    message = done.stdout.strip()
    assert message.startswith("RAISED MuJoCo cannot render headless: MUJOCO_GL='glx' (set by the")
    assert "DISPLAY is not set" in message
    assert "apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri" in message
    assert "apt-get install libosmesa6" in message


def test_invalid_backend_name_lists_valid_values() -> None:
    with pytest.raises(RenderingUnavailableError) as err:
        gl.check_backend_name("vulkan")
    assert str(err.value) == (
        "MuJoCo cannot render headless: MUJOCO_GL='vulkan' (set by the user) failed: it is not a "
        "valid value (import mujoco rejects it). Fix: for headless rendering install EGL "
        "(`apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri`) and set MUJOCO_GL=egl, or "
        "install OSMesa (`apt-get install libosmesa6`) and set MUJOCO_GL=osmesa, before mujoco "
        "is imported. Valid values on Linux: egl, osmesa, glfw, glx."
    )


def test_missing_egl_library_message_names_the_egl_packages() -> None:
    message = gl.unavailable_message("egl", "auto", "libEGL cannot be loaded")
    assert message == (
        "MuJoCo cannot render headless: MUJOCO_GL='egl' (chosen by mjcbf) failed: libEGL cannot "
        "be loaded. Fix: install EGL: `apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri` "
        "(or OSMesa: `apt-get install libosmesa6`, with MUJOCO_GL=osmesa)."
    )


def test_choice_keeps_the_users_value_and_prefers_egl() -> None:
    assert gl.choose_backend({"MUJOCO_GL": "OSMesa "}) == gl.BackendChoice("osmesa", "user")
    choice = gl.choose_backend({})
    if gl.egl_problem() is None:
        assert choice == gl.BackendChoice("egl", "auto")
    else:
        assert choice.name != "egl" and choice.notes[0].startswith("egl: ")


# --- sampling -------------------------------------------------------------------------------------
def test_frames_sample_the_run_in_real_time(paper_runs: dict[bool, Run]) -> None:
    run = paper_runs[True]
    rows = video.frame_rows(run, FPS)
    assert len(rows) == video.frame_count(run, FPS) == round(DURATION * FPS)
    shown = run.trajectory["t"][rows]
    expected = np.arange(len(rows)) / FPS
    assert np.all(np.abs(shown[1:] - expected[1:]) <= run.timestep / 2 + 1e-12)
    assert rows[0] == 0


@pytest.mark.parametrize(("width", "height"), [(641, 480), (640, 479)])
def test_odd_frame_size_is_refused(paper_runs: dict[bool, Run], width: int, height: int) -> None:
    odd, name = (width, "width") if width % 2 else (height, "height")
    with pytest.raises(InvalidParameterError) as err:
        video.write_video(paper_runs[True], Path("unused.mp4"), width=width, height=height)
    assert str(err.value) == (
        f"{name} must be even (H.264 video in yuv420p needs even frame sizes), got {odd}; "
        f"use {odd - 1} or {odd + 1}"
    )


def test_fps_must_be_positive(paper_runs: dict[bool, Run]) -> None:
    with pytest.raises(InvalidParameterError, match=r"^fps must be a finite number > 0 \[1/s\]"):
        video.render_frames(paper_runs[True], fps=0)


# --- videos ---------------------------------------------------------------------------------------
def test_mp4_decodes_with_the_frame_count_and_fps_of_real_time(
    rendering: str, paper_runs: dict[bool, Run], tmp_path: Path, read_video: Callable
) -> None:
    path = video.write_video(
        paper_runs[True], tmp_path / "run.mp4", fps=FPS, width=320, height=240, progress=False
    )
    frames = read_video(path)
    assert frames.shape == (round(DURATION * FPS), 240, 320, 3)
    assert frames.metadata.fps == pytest.approx(FPS)
    assert frames.mean() > 60 and frames.std() > 20  # not black, not flat


def test_frames_are_not_black_and_show_the_red_obstacle(
    rendering: str, paper_runs: dict[bool, Run]
) -> None:
    width, height = 320, 240
    run = paper_runs[False]
    frames = video.render_frames(run, fps=2, width=width, height=height, progress=False)
    assert frames.shape == (round(DURATION * 2), height, width, 3)
    assert frames.dtype == np.uint8 and frames.mean() > 60
    model = run.env.model
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    centre = np.array([0.0, -2.0, 0.0])
    column, row = _project(model, data, centre, width, height)
    np.testing.assert_allclose(
        video.project_points(model, data, centre[None], width, height)[0], (column, row)
    )
    # Frame 0: the tip is 0.68 m from the obstacle. The centre pixel itself shows the green
    # reference ghost's tip (r puts the tip at the obstacle's centre), so sample around it.
    frame = frames[0].astype(int)
    radius_px = 0.2 * ((height / 2) / math.tan(math.radians(model.cam_fovy[0]) / 2))
    radius_px /= float(data.cam_xpos[0, 2])
    for dx, dy in [(0.6, 0.0), (-0.6, 0.0), (0.0, -0.6), (0.45, -0.45), (-0.45, -0.45)]:
        r, g, b = frame[int(row - dy * radius_px), int(column + dx * radius_px)]
        assert r > 180 and r > g + 80 and r > b + 80, (dx, dy, (r, g, b))
    r, g, b = frame[int(row), int(column + 1.6 * radius_px)]  # outside: grey or white floor
    assert abs(r - g) < 20 and abs(r - b) < 20


def test_quality_mode_renders(rendering: str, paper_runs: dict[bool, Run]) -> None:
    fast = video.render_frames(paper_runs[True], fps=1, width=160, height=120, progress=False)
    fine = video.render_frames(
        paper_runs[True], fps=1, width=160, height=120, quality=True, progress=False
    )
    assert fine.shape == fast.shape and fine.mean() > 60
    assert not np.array_equal(fine, fast)


def test_comparison_video_puts_the_runs_side_by_side(
    rendering: str, paper_runs: dict[bool, Run], tmp_path: Path, read_video: Callable
) -> None:
    path = video.write_comparison_video(
        paper_runs[False],
        paper_runs[True],
        tmp_path / "cmp.mp4",
        fps=5,
        width=160,
        height=120,
        progress=False,
    )
    frames = read_video(path)
    assert frames.shape == (round(DURATION * 5), 120, 320, 3)
    last = frames[-1].astype(int)  # at 6 s the unfiltered arm is elsewhere than the filtered one
    assert np.abs(last[:, :160] - last[:, 160:]).mean() > 1.0


def test_comparison_panels_are_the_runs_own_frames(
    rendering: str, paper_runs: dict[bool, Run]
) -> None:
    """The two panels, drawn through one shared renderer into one reused frame, are each run's
    own video (as render_frames draws it alone) but for the 2 px edge between them."""
    runs = [paper_runs[False], paper_runs[True]]
    alone = [video.render_frames(run, fps=2, width=160, height=120, progress=False) for run in runs]
    both = [f.copy() for f in video._iter_frames(runs, 2, 160, 120, False, False)]
    assert len(both) == len(alone[0]) == round(DURATION * 2)
    for i, frame in enumerate(both):
        np.testing.assert_array_equal(frame[:, :158], alone[0][i][:, :158])
        np.testing.assert_array_equal(frame[:, 162:], alone[1][i][:, 2:])
        assert np.all(frame[:, 158:162] == video._EDGE_RGB)
    assert not np.array_equal(alone[0][0], alone[0][-1])  # frames are kept, not the last one


def test_equal_models_share_one_renderer_of_the_frame_size(
    rendering: str, paper_runs: dict[bool, Run]
) -> None:
    """One canvas for equal models (the two runs of a comparison), another for a different one;
    each renderer's offscreen buffer is the frame (the arm's asset asks for 1920x1080), also
    when the frame is larger than the asset's."""
    env = TwoLinkArmEnv(gravity=9.81)
    env.close()  # its model stays
    other = env.model
    models = [paper_runs[False].env.model, paper_runs[True].env.model, other]
    assert models[0] is not models[1] and models[0].vis.global_.offwidth == 1920
    with contextlib.ExitStack() as stack:
        canvases = video._canvases(models, 2000, 1200, False, stack)
        assert canvases[0] is canvases[1] and canvases[2] is not canvases[0]
        for canvas in canvases:
            buffer = canvas.model.vis.global_
            assert (buffer.offwidth, buffer.offheight) == (2000, 1200)
            assert canvas.renderer.render().shape == (1200, 2000, 3)
        assert models[0].vis.global_.offwidth == 1920  # the run's model is untouched
    assert all(canvas.renderer._mjr_context is None for canvas in canvases)  # closed


def test_pixel_set_holds_each_pixel_once() -> None:
    pixels = video._PixelSet(4, 5)
    pixels.add(np.array([0, 1, 3]), np.array([4, 2, 0]))
    pixels.add(np.array([1, 2]), np.array([2, 2]))  # (1, 2) is held already
    assert list(zip(pixels.rows, pixels.columns, strict=True)) == [(0, 4), (1, 2), (3, 0), (2, 2)]
    pixels.clear()
    assert pixels.rows.size == pixels.columns.size == 0
    pixels.add(np.array([1]), np.array([2]))  # held again after clear
    assert list(zip(pixels.rows, pixels.columns, strict=True)) == [(1, 2)]


def _open_renderers() -> dict[int, mujoco.Renderer]:
    """Live ``mujoco.Renderer`` objects that still hold their rendering context (by id)."""
    return {
        id(obj): obj
        for obj in gc.get_objects()
        if type(obj) is mujoco.Renderer and obj._mjr_context is not None  # no __class__ lookups
    }


def test_a_video_failing_mid_way_has_closed_its_renderer(
    rendering: str, paper_runs: dict[bool, Run], tmp_path: Path
) -> None:
    """The encoder fails while frames are being rendered (the path is a folder, ffmpeg exits, a
    640x480 frame overflows the pipe: broken pipe): when the error reaches the caller, the
    renderer is closed, not left to the garbage collector (the traceback the caller holds
    keeps the suspended frame generator alive)."""
    before = set(_open_renderers())
    path = tmp_path / "folder.mp4"
    path.mkdir()
    with pytest.raises(RuntimeError, match=r"folder\.mp4") as failure:
        video.write_video(paper_runs[True], path, fps=30, width=640, height=480, progress=False)
    assert failure.value.__traceback__ is not None  # held, as a caller's `except` holds it
    assert set(_open_renderers()) - before == set()


# --- figures ------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("pair", "width_px", "height_px", "dpi"), [(True, 800, 500, 100), (False, 901, 577, 96)]
)
def test_figures_are_pngs_of_the_requested_size(
    paper_runs: dict[bool, Run],
    tmp_path: Path,
    pair: bool,
    width_px: int,
    height_px: int,
    dpi: float,
) -> None:
    runs = [paper_runs[False], paper_runs[True]] if pair else [paper_runs[True]]
    paths = figures.write_figures(runs, tmp_path, width_px=width_px, height_px=height_px, dpi=dpi)
    assert set(paths) == set(figures.FIGURE_NAMES)
    for name, path in paths.items():
        assert path == tmp_path / f"{name}.png"
        assert path.read_bytes()[:8] == PNG_SIGNATURE
        with Image.open(path) as image:
            assert image.format == "PNG" and image.size == (width_px, height_px)


def _data_lines(figure) -> dict[str, Line2D]:
    ax = figure.axes[0]
    return {
        line.get_label(): line for line in ax.get_lines() if not line.get_label().startswith("_")
    }


def test_h_figure_plots_the_trajectory_and_filtered_never_goes_below_zero(
    paper_runs: dict[bool, Run],
) -> None:
    figure = figures.h_figure([paper_runs[False], paper_runs[True]])
    lines = _data_lines(figure)
    assert {"unfiltered", "filtered"} <= set(lines)
    for filtered, label in ((False, "unfiltered"), (True, "filtered")):
        traj = paper_runs[filtered].trajectory
        np.testing.assert_array_equal(lines[label].get_ydata(), traj["h"])
        np.testing.assert_array_equal(lines[label].get_xdata(), traj["t"])
    assert np.min(lines["filtered"].get_ydata()) >= 0.0
    assert np.min(lines["unfiltered"].get_ydata()) < 0.0  # the comparison shows the violation
    assert paper_runs[True].summary["filter_active_steps"] > 0
    title = figure.axes[0].get_title()
    assert "unfiltered vs filtered" in title and figure.axes[0].get_xlabel() == "time t [s]"


def test_one_run_figures_say_which_run(paper_runs: dict[bool, Run]) -> None:
    for filtered, word in ((False, "unfiltered"), (True, "filtered")):
        for build in figures.FIGURES.values():
            figure = build([paper_runs[filtered]])
            title = figure.get_suptitle() or figure.axes[0].get_title()
            assert title.endswith(f"paper scenario, {word}"), title


def test_torque_figure_is_gear_times_ctrl(paper_runs: dict[bool, Run]) -> None:
    run = paper_runs[True]
    figure = figures.torque_figure([run])
    gear = run.env.params.gear
    for joint, ax in enumerate(figure.axes[:2]):
        lines = {line.get_label(): np.asarray(line.get_ydata()) for line in ax.get_lines()}
        u, u_nominal = run.trajectory["u"][:, joint], run.trajectory["u_nominal"][:, joint]
        np.testing.assert_array_equal(lines["filtered: applied"], gear * u)
        np.testing.assert_array_equal(lines["filtered: nominal PD"], gear * u_nominal)
        assert ax.get_ylabel() == rf"$\tau_{joint + 1}$ [N·m]"


def test_figures_take_one_or_two_runs(paper_runs: dict[bool, Run], tmp_path: Path) -> None:
    with pytest.raises(InvalidParameterError) as err:
        figures.write_figures([paper_runs[True]] * 3, tmp_path)
    assert str(err.value) == "runs must hold 1 run or 2 runs to compare, got 3"
