"""``import mjcbf`` has no side effects; the command line chooses ``MUJOCO_GL`` before mujoco;
a process that imported mujoco without ``MUJOCO_GL`` renders, or is told the fix.

Each case runs in a fresh Python process with ``MUJOCO_GL``, ``DISPLAY`` and ``WAYLAND_DISPLAY``
unset (the test process itself chose its backend in conftest.py).
"""

from __future__ import annotations

import importlib.metadata
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

import mjcbf
from mjcbf.viz import gl

ROOT = Path(__file__).resolve().parents[1]
HEADLESS_ENV = {
    k: v
    for k, v in os.environ.items()
    if k not in ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY", "PYOPENGL_PLATFORM")
}
ENV_IDS = [
    mjcbf.ENV_ID,
    mjcbf.REACH_ENV_ID,
    mjcbf.REACH_V1_ENV_ID,
    mjcbf.ARM7_ENV_ID,
    mjcbf.ARM7_REACH_ENV_ID,
]
FIX = ("set MUJOCO_GL=egl", "set MUJOCO_GL=osmesa", "before mujoco is imported")

# Records MUJOCO_GL at the moment `mujoco` is first imported (a finder that finds nothing).
RECORD_MUJOCO_IMPORT = """
import os, sys
seen = {}
class Recorder:
    def find_spec(self, name, path=None, target=None):
        if name == "mujoco" and "at_mujoco_import" not in seen:
            seen["at_mujoco_import"] = os.environ.get("MUJOCO_GL")
        return None
sys.meta_path.insert(0, Recorder())
"""


def _python(script: str) -> dict:
    """Run ``script`` in a fresh headless process; the JSON it prints last."""
    done = subprocess.run(
        [sys.executable, "-c", script],
        env=HEADLESS_ENV,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    assert "GLFWError" not in done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_import_mjcbf_registers_the_envs_and_does_nothing_else() -> None:
    script = (
        "import json, os, sys\n"
        "import gymnasium as gym\n"
        "import mjcbf\n"
        "state = lambda: {\n"
        "    'MUJOCO_GL': os.environ.get('MUJOCO_GL'),\n"
        "    'viz': sorted(m for m in sys.modules if m.startswith('mjcbf.viz')),\n"
        "    'mujoco': 'mujoco' in sys.modules,\n"
        "}\n"
        "after_import = state()\n"
        "ids = [i for i in gym.registry if i.startswith('mjcbf/')]\n"
        "exported = {name: type(getattr(mjcbf, name)).__name__ for name in mjcbf.__all__}\n"
        "print(json.dumps({'import': after_import, 'ids': ids, 'api': state(),\n"
        "                  'exported': sorted(exported), 'version': mjcbf.__version__}))\n"
    )
    out = _python(script)
    assert out["import"] == {"MUJOCO_GL": None, "viz": [], "mujoco": False}
    assert sorted(out["ids"]) == sorted(ENV_IDS)
    # Every name of __all__ loads (the filter and wrappers import mujoco), still without GL.
    assert out["exported"] == sorted(mjcbf.__all__)
    assert out["api"] == {"MUJOCO_GL": None, "viz": [], "mujoco": True}
    assert out["version"] == mjcbf.__version__


def test_version_is_the_package_metadata() -> None:
    pyproject = (ROOT / "pyproject.toml").read_text(encoding="utf-8")
    declared = re.search(r'^version = "([^"]+)"$', pyproject, flags=re.M)
    assert declared is not None
    assert mjcbf.__version__ == importlib.metadata.version("mjcbf") == declared.group(1)


@pytest.mark.parametrize(
    "entry",
    [
        "import mjcbf.cli",
        # python -m mjcbf.cli --help
        "import runpy\nsys.argv = ['mjcbf', '--help']\n"
        "try:\n    runpy.run_module('mjcbf.cli', run_name='__main__')\n"
        "except SystemExit:\n    pass\n",
    ],
    ids=["import", "python-m"],
)
def test_command_line_chooses_gl_before_mujoco_is_imported(entry: str) -> None:
    script = (
        RECORD_MUJOCO_IMPORT
        + entry
        + "\nimport json\n"
        + "from mjcbf.viz import gl\n"
        + "print(json.dumps({**seen, 'now': os.environ.get('MUJOCO_GL'), "
        + "'choice': [gl.CHOICE.name, gl.CHOICE.source]}))\n"
    )
    out = _python(script)
    name, source = out["choice"]
    assert "at_mujoco_import" in out  # the command line imports mujoco
    if source == "none":  # neither EGL nor OSMesa on this machine: left unset
        assert out["at_mujoco_import"] is None and out["now"] is None
    else:
        assert source == "auto" and name in gl.HEADLESS_BACKENDS
        assert out["at_mujoco_import"] == out["now"] == name


def _render_first_frame(before: str = "") -> dict:
    """A user's process: mujoco imported without MUJOCO_GL, then mjcbf's env renders."""
    script = (
        "import json, os\n"
        "import mujoco, gymnasium as gym\n"
        "import mjcbf\n"
        f"{before}\n"
        "env = gym.make('mjcbf/TwoLinkArm-v0', render_mode='rgb_array')\n"
        "env.reset(seed=0)\n"
        "try:\n"
        "    image = env.render()\n"
        "    out = {'shape': list(image.shape), 'varied': bool(image.std() > 0)}\n"
        "except mjcbf.RenderingUnavailableError as err:\n"
        "    out = {'raised': str(err)}\n"
        "env.close()\n"
        "print(json.dumps({**out, 'MUJOCO_GL': os.environ.get('MUJOCO_GL')}))\n"
    )
    return _python(script)


def test_first_render_after_mujoco_without_mujoco_gl_works_or_names_the_fix() -> None:
    out = _render_first_frame()
    if "raised" in out:
        assert all(part in out["raised"] for part in FIX), out["raised"]
        working = [name for name in gl.HEADLESS_BACKENDS if gl.probe_backend(name) is None]
        assert not working, f"MUJOCO_GL={working[0]} works in a fresh process: {out['raised']}"
    else:
        assert out["shape"] == [480, 640, 3] and out["varied"]
        assert out["MUJOCO_GL"] in gl.HEADLESS_BACKENDS  # switched, for Gymnasium's renderer


def test_first_render_without_any_headless_backend_names_the_fix() -> None:
    out = _render_first_frame(
        "from mjcbf.viz import gl\n"
        "gl.CHOICE = gl.BackendChoice('', 'none', ('egl: no libEGL', 'osmesa: no libOSMesa'))"
    )
    assert out["raised"].startswith(
        "MuJoCo cannot render headless: no backend is usable: egl: no libEGL; osmesa: no libOSMesa."
    )
    assert all(part in out["raised"] for part in FIX), out["raised"]
    assert out["MUJOCO_GL"] is None


def test_first_render_after_opengl_was_loaded_names_the_fix() -> None:
    out = _render_first_frame("import OpenGL.GL")
    if gl.CHOICE.source == "none":
        pytest.skip("no headless backend to switch to on this machine")
    assert "PyOpenGL was already loaded for platform 'default'" in out["raised"]
    assert all(part in out["raised"] for part in FIX), out["raised"]


@pytest.mark.parametrize(
    ("gl", "renders", "code"),
    [("disable", False, 0), ("disable", True, 2), ("bogus", False, 2)],
    ids=["disable-no-video", "disable-video", "invalid"],
)
def test_a_mujoco_gl_that_cannot_render_fails_only_what_renders(
    gl: str, renders: bool, code: int, tmp_path: Path
) -> None:
    """MUJOCO_GL=disable: mujoco loads, so a run without video works and one with video is a
    one-line error; a value mujoco rejects ends every command with that line."""
    argv = ["simulate", "--duration", "0.2", "--quiet", "--out", str(tmp_path / "run")]
    if not renders:
        argv += ["--no-video", "--no-plots"]
    done = subprocess.run(
        [sys.executable, "-m", "mjcbf.cli", *argv],
        env={**HEADLESS_ENV, "MUJOCO_GL": gl},
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert done.returncode == code, done.stderr
    if code:
        assert done.stderr.startswith("mjcbf: error: MuJoCo cannot render headless")
        assert "Traceback" not in done.stderr and done.stderr.count("\n") == 1
    else:
        assert (tmp_path / "run" / "summary.json").is_file()
