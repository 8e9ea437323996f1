"""Headless OpenGL for MuJoCo: choose ``MUJOCO_GL`` before MuJoCo is imported, then verify it.

MuJoCo reads the environment variable ``MUJOCO_GL`` once, when ``mujoco`` is first imported
anywhere in the process, and picks its offscreen OpenGL context from it (``egl``, ``osmesa``,
``glx``/``glfw``). ``import mjcbf`` chooses nothing. Importing this module (``mjcbf.viz``
imports it first; the ``mjcbf`` command line imports it before anything else) does the choosing:

1. ``MUJOCO_GL`` set by the user: kept as it is. Imported before ``mujoco``, this module checks
   it, so that a value with which ``import mujoco`` would fail (unknown, or ``osmesa`` without
   libOSMesa) raises :class:`~mjcbf.errors.RenderingUnavailableError` with the fix instead.
2. Unset (Linux): ``egl`` if an EGL device display can be initialized (a ~40 ms ctypes probe,
   the same calls MuJoCo makes), else ``osmesa`` if ``libOSMesa`` loads; imported before
   ``mujoco``, this module sets ``os.environ`` to the choice. If neither works, ``MUJOCO_GL``
   stays unset (``import mujoco`` still works) and :func:`require_rendering` raises with the fix.

Imported after ``mujoco``, this module changes nothing. If ``mujoco`` was imported with
``MUJOCO_GL`` unset (it then uses GLFW, which needs a display), :func:`require_rendering` (called
before the first render of mjcbf's envs and videos) switches MuJoCo's offscreen context class to
the headless backend chosen here, as long as PyOpenGL has not been loaded for another platform,
and sets ``os.environ["MUJOCO_GL"]`` to it (Gymnasium's renderer reads it). That must happen
before anything tries to render: after one failed GLFW attempt MuJoCo's GL loader stays broken
for the rest of the process. To rely on none of this, set ``MUJOCO_GL=egl`` (or ``osmesa``)
before ``mujoco`` is imported.

:func:`require_rendering` verifies, once per process, that a context can be made by building a
tiny :class:`mujoco.Renderer`; on failure it raises ``RenderingUnavailableError`` naming the
backend, why it failed, and the fix.
"""

from __future__ import annotations

import ctypes
import importlib
import os
import subprocess
import sys
import warnings
from dataclasses import dataclass
from typing import Any

from mjcbf.errors import RenderingUnavailableError

HEADLESS_BACKENDS = ("egl", "osmesa")
"""Headless backends, in the order they are tried when ``MUJOCO_GL`` is unset."""

DISPLAY_BACKENDS = ("glfw", "glx")
"""Backends that need a window system (X11 ``DISPLAY`` or Wayland)."""

VALID_BACKENDS = (*HEADLESS_BACKENDS, *DISPLAY_BACKENDS)
"""``MUJOCO_GL`` values that render on Linux (MuJoCo also accepts aliases of glfw and "disable")."""

EGL_FIX = "apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri"
OSMESA_FIX = "apt-get install libosmesa6"
INSTALL_HINT = (
    f"for headless rendering install EGL (`{EGL_FIX}`) and set MUJOCO_GL=egl, or install OSMesa "
    f"(`{OSMESA_FIX}`) and set MUJOCO_GL=osmesa, before mujoco is imported"
)

# MuJoCo's own spellings (mujoco/rendering/classic/gl_context.py), lower-cased and stripped.
_GLFW_ALIASES = ("", "enable", "enabled", "on", "true", "1", "glfw")
_DISABLED = ("disable", "disabled", "off", "false", "0")
_DISPLAY_OR_ALIAS = (*DISPLAY_BACKENDS, *_GLFW_ALIASES[1:])
_EGL_LIBRARIES = ("libEGL.so.1", "libEGL.so")
_OSMESA_LIBRARIES = ("libOSMesa.so.8", "libOSMesa.so.6", "libOSMesa.so")
_EGL_PLATFORM_DEVICE_EXT = 0x313F
_MAX_EGL_DEVICES = 16
_PROBE_TIMEOUT = 120.0  # [s] for probe_backend's subprocess
_PROBE_SCRIPT = """
import mujoco
model = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='0.1'/></worldbody></mujoco>")
with mujoco.Renderer(model, 16, 16) as renderer:
    renderer.update_scene(mujoco.MjData(model))
    renderer.render()
print("ok")
"""


@dataclass(frozen=True)
class BackendChoice:
    """The ``MUJOCO_GL`` value this process uses and how it was decided.

    Attributes:
        name: Backend (``"egl"``, ``"osmesa"``, ``"glfw"``, ...); ``""`` when none was usable.
        source: ``"user"`` (``MUJOCO_GL`` was set), ``"auto"`` (chosen here) or ``"none"``.
        notes: Why the automatic choice skipped the other backends (empty for ``"user"``).
    """

    name: str
    source: str
    notes: tuple[str, ...] = ()


def _load_first(names: tuple[str, ...]) -> tuple[ctypes.CDLL | None, str]:
    errors = []
    for name in names:
        try:
            return ctypes.CDLL(name), ""
        except OSError as exc:
            errors.append(str(exc))
    return None, "; ".join(errors)


def egl_problem() -> str | None:
    """Why no EGL device display can be initialized, or None if one can (ctypes, no MuJoCo).

    Makes the calls MuJoCo's EGL context makes first: ``eglQueryDevicesEXT``,
    ``eglGetPlatformDisplayEXT(EGL_PLATFORM_DEVICE_EXT, ...)``, ``eglInitialize``, then
    ``eglTerminate`` (skipped once MuJoCo's EGL context holds that display). About 40 ms with
    Mesa's llvmpipe.
    """
    try:
        return _egl_problem()
    except Exception as exc:  # a broken driver stack must not break `import mjcbf.viz`
        return f"the EGL probe failed: {type(exc).__name__}: {exc}"


def _egl_problem() -> str | None:
    lib, error = _load_first(_EGL_LIBRARIES)
    if lib is None:
        return f"libEGL cannot be loaded ({error})"
    get_proc = lib.eglGetProcAddress
    get_proc.restype = ctypes.c_void_p
    get_proc.argtypes = [ctypes.c_char_p]
    query_address = get_proc(b"eglQueryDevicesEXT")
    display_address = get_proc(b"eglGetPlatformDisplayEXT")
    if not query_address or not display_address:
        return "libEGL lacks the EGL_EXT_device_enumeration / EGL_EXT_platform_device extensions"
    query_devices = ctypes.CFUNCTYPE(
        ctypes.c_uint, ctypes.c_int, ctypes.POINTER(ctypes.c_void_p), ctypes.POINTER(ctypes.c_int)
    )(query_address)
    get_display = ctypes.CFUNCTYPE(
        ctypes.c_void_p, ctypes.c_uint, ctypes.c_void_p, ctypes.c_void_p
    )(display_address)
    devices = (ctypes.c_void_p * _MAX_EGL_DEVICES)()
    count = ctypes.c_int(0)
    if not query_devices(_MAX_EGL_DEVICES, devices, ctypes.byref(count)) or count.value < 1:
        return "EGL reports no devices (no EGL vendor driver such as libegl-mesa0 is installed)"
    lib.eglInitialize.restype = ctypes.c_uint
    lib.eglInitialize.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
    lib.eglTerminate.argtypes = [ctypes.c_void_p]
    for index in range(count.value):
        display = get_display(_EGL_PLATFORM_DEVICE_EXT, devices[index], None)
        if display and lib.eglInitialize(display, None, None):
            # A device's display is a process-wide singleton: leave it be once MuJoCo uses it.
            if getattr(sys.modules.get("mujoco.egl"), "EGL_DISPLAY", None) is None:
                lib.eglTerminate(display)
            return None
    return f"none of the {count.value} EGL device(s) could be initialized"


def osmesa_problem() -> str | None:
    """Why ``libOSMesa`` cannot be loaded, or None if it can."""
    lib, error = _load_first(_OSMESA_LIBRARIES)
    return None if lib is not None else f"libOSMesa cannot be loaded ({error})"


def _problem(name: str) -> str | None:
    return egl_problem() if name == "egl" else osmesa_problem()


def _fix_for(name: str) -> str:
    if name == "egl":
        return f"install EGL: `{EGL_FIX}` (or OSMesa: `{OSMESA_FIX}`, with MUJOCO_GL=osmesa)"
    if name == "osmesa":
        return f"install OSMesa: `{OSMESA_FIX}` (or EGL: `{EGL_FIX}`, with MUJOCO_GL=egl)"
    return INSTALL_HINT


def unavailable_message(name: str, source: str, reason: str) -> str:
    """The text of :class:`RenderingUnavailableError`: backend, why it failed, and the fix.

    Args:
        name: The ``MUJOCO_GL`` value that failed ("" when none was usable).
        source: ``"user"``, ``"auto"``, ``"none"`` or ``"mujoco"`` (see :class:`BackendChoice`).
        reason: What went wrong.
    """
    origin = {
        "user": "set by the user",
        "auto": "chosen by mjcbf",
        "mujoco": "MuJoCo's choice when it was imported",
    }.get(source, "")
    has_display = os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    if name in _DISPLAY_OR_ALIAS and not has_display:
        reason += "; GLFW/GLX needs a display and DISPLAY is not set"
    fix = _fix_for(name)
    if not name:
        return f"MuJoCo cannot render headless: no backend is usable: {reason}. Fix: {fix}."
    backend = f"MUJOCO_GL={name!r}" + (f" ({origin})" if origin else "")
    return f"MuJoCo cannot render headless: {backend} failed: {reason}. Fix: {fix}."


def check_backend_name(name: str) -> None:
    """Raise if ``name`` is not a ``MUJOCO_GL`` value that can render on this platform.

    Raises:
        RenderingUnavailableError: ``name`` is unknown (``import mujoco`` itself would raise
            RuntimeError) or disables rendering; the message lists the valid values and the fix.
    """
    value = name.lower().strip()
    if sys.platform.startswith("linux") and value not in (*VALID_BACKENDS, *_GLFW_ALIASES):
        if value in _DISABLED:
            reason = "it disables rendering"
        else:
            reason = "it is not a valid value (import mujoco rejects it)"
        raise RenderingUnavailableError(
            unavailable_message(name, "user", reason)
            + f" Valid values on Linux: {', '.join(VALID_BACKENDS)}."
        )


def choose_backend(environ: dict[str, str] | None = None) -> BackendChoice:
    """Decide the backend for a process whose environment is ``environ`` (pure, no MuJoCo).

    Args:
        environ: Environment to read; ``os.environ`` when None. It is not modified.

    Returns:
        The user's ``MUJOCO_GL`` if set, else the first of :data:`HEADLESS_BACKENDS` that works
        here, else ``BackendChoice("", "none", notes)``.
    """
    env = os.environ if environ is None else environ
    user = env.get("MUJOCO_GL", "").strip()
    if user:
        return BackendChoice(user.lower(), "user")
    if not sys.platform.startswith("linux"):
        return BackendChoice("", "none", ("automatic choice is only made on Linux",))
    notes: list[str] = []
    for name in HEADLESS_BACKENDS:
        problem = _problem(name)
        if problem is None:
            return BackendChoice(name, "auto", tuple(notes))
        notes.append(f"{name}: {problem}")
    return BackendChoice("", "none", tuple(notes))


def _mujoco_gl_modules() -> list[Any]:
    names = ("mujoco.rendering.classic.gl_context", "mujoco.gl_context")
    return [sys.modules[name] for name in names if name in sys.modules]


def _read_by_mujoco() -> str:
    """``MUJOCO_GL`` as ``mujoco`` read it at its import (lower-cased; "" when unset)."""
    modules = _mujoco_gl_modules()
    return str(getattr(modules[0], "_MUJOCO_GL", "")) if modules else ""


def active_backend() -> str:
    """The backend MuJoCo's offscreen :class:`mujoco.Renderer` uses now (imports mujoco).

    Returns:
        ``"egl"``, ``"osmesa"``, ``"glfw"``, ``"cgl"``, ``"missing"`` (its OpenGL bindings failed to
        import) or ``"disabled"``.
    """
    import mujoco  # noqa: F401  (loads the gl_context modules)

    for module in _mujoco_gl_modules():
        context = getattr(module, "GLContext", None)
        if context is None:
            return "disabled"
        owner = str(getattr(context, "__module__", ""))
        if owner.startswith("mujoco.") and "gl_context" not in owner:
            return owner.rsplit(".", 1)[-1]
        return "missing"
    return "disabled"


def _switch_late(name: str) -> None:
    """Point MuJoCo's offscreen context class at backend ``name`` after ``mujoco`` was imported.

    Raises:
        RenderingUnavailableError: PyOpenGL is already loaded for another platform.
    """
    platform = os.environ.get("PYOPENGL_PLATFORM", "").lower()
    if "OpenGL" in sys.modules and platform != name:
        raise RenderingUnavailableError(
            unavailable_message(
                "glfw",
                "mujoco",
                f"PyOpenGL was already loaded for platform {platform or 'default'!r}, so it "
                f"cannot be switched to {name!r}",
            )
            + " Set it before OpenGL is imported too."
        )
    context = importlib.import_module(f"mujoco.{name}").GLContext
    for module in [*_mujoco_gl_modules(), sys.modules["mujoco"]]:
        module.GLContext = context


def _select_at_import() -> BackendChoice:
    """Choose the backend; imported before ``mujoco``, check the user's or set the chosen one."""
    choice = choose_backend()
    if "mujoco" in sys.modules:  # too late for the variable: require_rendering() switches
        return choice
    if choice.source == "user":
        check_backend_name(choice.name)
        if choice.name in HEADLESS_BACKENDS and (problem := _problem(choice.name)):
            # Without its library, `import mujoco` fails for this backend (osmesa:
            # AttributeError inside PyOpenGL): say so now, with the fix.
            raise RenderingUnavailableError(unavailable_message(choice.name, "user", problem))
    elif choice.source == "auto":
        os.environ["MUJOCO_GL"] = choice.name
    return choice


def _switch_if_mujoco_chose_glfw() -> None:
    """If ``mujoco`` found ``MUJOCO_GL`` unset it chose GLFW (needs a display): switch its context
    class to :data:`CHOICE` before anything tries to render (a failed GLFW attempt poisons
    MuJoCo's GL loader for the rest of the process).

    Raises:
        RenderingUnavailableError: The switch is not possible (message with the fix).
    """
    if CHOICE.source != "auto" or _read_by_mujoco() != "" or active_backend() == CHOICE.name:
        return
    try:
        _switch_late(CHOICE.name)
    except RenderingUnavailableError:
        raise
    except Exception as exc:  # e.g. PyOpenGL cannot load the backend's library
        reason = f"{type(exc).__name__}: {exc}"
        raise RenderingUnavailableError(unavailable_message(CHOICE.name, "auto", reason)) from exc
    # Gymnasium's MujocoRenderer picks its context from the variable, at each construction.
    os.environ["MUJOCO_GL"] = CHOICE.name


CHOICE = _select_at_import()
"""What this process uses; decided when this module was first imported."""

_verified: str | None = None
_failure: str | None = None  # a failed check is not retried: MuJoCo's GL loader stays broken


def _make_tiny_renderer() -> None:
    import mujoco

    model = mujoco.MjModel.from_xml_string(
        "<mujoco><worldbody><geom size='0.1'/></worldbody></mujoco>"
    )
    with mujoco.Renderer(model, 16, 16) as renderer:
        renderer.update_scene(mujoco.MjData(model))
        renderer.render()


def require_rendering() -> str:
    """Make sure MuJoCo can make an OpenGL context in this process (checked once, then cached).

    Call it before the first render: if ``mujoco`` was imported with ``MUJOCO_GL`` unset, it first
    switches MuJoCo's offscreen context to the headless backend chosen here (see the module).

    Returns:
        The backend in use (e.g. ``"egl"``).

    Raises:
        RenderingUnavailableError: No context can be made; the message names the backend, why it
            failed and the packages to install.
    """
    global _verified, _failure
    if _verified is not None:
        return _verified
    if _failure is None:
        try:
            _verified = _verify()
            return _verified
        except RenderingUnavailableError as exc:
            _failure = str(exc)
    raise RenderingUnavailableError(_failure)


def _verify() -> str:
    import mujoco  # noqa: F401  (loads the gl_context modules)

    _switch_if_mujoco_chose_glfw()
    if CHOICE.source == "none":
        raise RenderingUnavailableError(
            unavailable_message("", "none", "; ".join(CHOICE.notes) or "no backend found")
        )
    name, source = CHOICE.name, CHOICE.source
    read = _read_by_mujoco()
    if not (source == "auto" and read == "") and read != name:
        # MUJOCO_GL was set or changed after mujoco was imported: report what mujoco uses.
        name, source = read or "glfw", "mujoco"
    check_backend_name(name)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            _make_tiny_renderer()
        except Exception as exc:  # any failure of the GL stack means "cannot render"
            details = [f"{type(exc).__name__}: {exc}".strip()]
            details += [str(w.message) for w in caught][:2]
            raise RenderingUnavailableError(
                unavailable_message(name, source, "; ".join(details))
            ) from exc
    return name


def rendering_problem() -> str | None:
    """The message of :func:`require_rendering`'s error, or None if rendering works."""
    try:
        require_rendering()
    except RenderingUnavailableError as exc:
        return str(exc)
    return None


def probe_backend(name: str, timeout: float = _PROBE_TIMEOUT) -> str | None:
    """Try backend ``name`` in a fresh Python process (``MUJOCO_GL=name``); ~1 s.

    Args:
        name: ``MUJOCO_GL`` value to try.
        timeout: Limit for the subprocess [s].

    Returns:
        None if a context could be made there, else the subprocess's error output (last line).
    """
    env = {**os.environ, "MUJOCO_GL": name}
    env.pop("PYOPENGL_PLATFORM", None)
    try:
        done = subprocess.run(
            [sys.executable, "-c", _PROBE_SCRIPT],
            env=env,
            capture_output=True,
            text=True,
            timeout=timeout,
            check=False,
        )
    except subprocess.TimeoutExpired:
        return f"MUJOCO_GL={name}: no answer within {timeout} s"
    if done.returncode == 0 and done.stdout.strip().endswith("ok"):
        return None
    lines = [line for line in done.stderr.strip().splitlines() if line.strip()]
    return f"MUJOCO_GL={name}: " + (lines[-1] if lines else f"exit status {done.returncode}")
