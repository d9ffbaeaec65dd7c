"""Choosing the offscreen OpenGL backend before MuJoCo is imported.

MuJoCo reads ``MUJOCO_GL`` once, at import. When the user has not set it, we probe EGL and then
OSMesa in a short child process (a failed GL start can abort a process) and export the first that
works, so child processes inherit the choice. If neither works, importing still succeeds (scene
building and physics need no GL) and :func:`require_gl` raises a one-line error naming the
missing system libraries.
"""

from __future__ import annotations

import os
import subprocess
import sys

from aqf.errors import GLUnavailableError

GL_PACKAGES = {"egl": "libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0", "osmesa": "libosmesa6"}
_PROBE = (
    "import mujoco, numpy as np\n"
    "m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size=\"1\"/></worldbody></mujoco>')\n"
    "r = mujoco.Renderer(m, 8, 8); r.update_scene(mujoco.MjData(m)); r.render(); print('ok')\n"
)
_state: dict[str, str | None] = {"backend": None, "error": None}


def _probe(backend: str) -> str | None:
    env = dict(os.environ, MUJOCO_GL=backend)
    env.pop("PYOPENGL_PLATFORM", None)
    try:
        out = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return str(exc)
    if out.returncode == 0 and "ok" in out.stdout:
        return None
    lines = (out.stderr or out.stdout).strip().splitlines()
    return lines[-1] if lines else f"exit code {out.returncode}"


def configure_gl(preferred: str = "auto") -> str | None:
    """Sets ``MUJOCO_GL`` (if unset) to a working backend; returns it, or None if none works."""
    if _state["backend"] is not None:
        return _state["backend"]
    current = os.environ.get("MUJOCO_GL", "").strip().lower()
    if current:
        _state["backend"] = current
        return current
    if "mujoco" in sys.modules:  # too late to choose: MuJoCo already read the variable
        return None
    order = ["egl", "osmesa"] if preferred == "auto" else [preferred]
    errors = []
    for backend in order:
        err = _probe(backend)
        if err is None:
            os.environ["MUJOCO_GL"] = backend
            if backend == "osmesa":
                os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
            _state["backend"] = backend
            return backend
        errors.append(f"{backend}: {err}")
    os.environ["MUJOCO_GL"] = order[0]
    _state["error"] = "; ".join(errors)
    return None


def require_gl() -> str:
    """Raises GLUnavailableError (naming the Debian packages) if no backend could start."""
    backend = configure_gl()
    if backend is None and _state["error"] is not None:
        pkgs = " / ".join(f"{k}: {v}" for k, v in GL_PACKAGES.items())
        raise GLUnavailableError(
            f"offscreen rendering unavailable (neither EGL nor OSMesa started: {_state['error']}); "
            f"install the Debian packages ({pkgs}) or run `make setup` as root"
        )
    return backend or os.environ.get("MUJOCO_GL", "")


def render_error(exc: BaseException) -> GLUnavailableError:
    backend = os.environ.get("MUJOCO_GL", "egl")
    pkgs = GL_PACKAGES.get(backend, GL_PACKAGES["egl"])
    return GLUnavailableError(
        f"cannot start {backend} rendering ({type(exc).__name__}: {exc}); missing system libraries? install: {pkgs}"
    )


def import_mujoco():
    """Imports MuJoCo after the GL backend has been chosen (use this instead of ``import mujoco``)."""
    configure_gl()
    import mujoco  # noqa: PLC0415  (import deliberately deferred until MUJOCO_GL is set)

    return mujoco
