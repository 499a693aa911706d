"""What must happen before MuJoCo and MJX are first imported (by `import mjx_race`).

MuJoCo picks its OpenGL backend, and mujoco-mjx tries its optional Warp backend, at import time.
"""

from __future__ import annotations

import contextlib
import ctypes
import importlib
import io
import os
import sys

# MuJoCo picks its OpenGL backend when imported: headless Linux renders with EGL (a GPU's, or
# Mesa's software one); MUJOCO_GL set by the user (osmesa, glfw, ...) wins.
if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")

# The names PyOpenGL's OSMesa platform dlopens, in its order (OpenGL/platform/ctypesloader.py).
OSMESA_LIBRARIES = ("libOSMesa.so",) + tuple(f"libOSMesa.so.{v}" for v in range(9, -1, -1))


def _osmesa_missing() -> bool:
    """Whether MUJOCO_GL=osmesa asks for an OSMesa library that cannot be loaded."""
    if not sys.platform.startswith("linux") or os.environ.get("MUJOCO_GL", "").strip().lower() != "osmesa":
        return False
    for name in OSMESA_LIBRARIES:
        try:
            ctypes.CDLL(name, mode=ctypes.RTLD_GLOBAL)  # as PyOpenGL would, a moment later
            return False
        except OSError:
            continue
    return True


# Without the library, PyOpenGL raises AttributeError ('NoneType' ... 'glGetError') from inside
# `import mujoco`, which only catches ImportError, so no program could even import MuJoCo. Marking
# mujoco.osmesa unimportable turns that into the ImportError MuJoCo expects (its GL context then
# fails on first use, as with a missing EGL); render.py reports GL_BACKEND_ERROR up front.
GL_BACKEND_ERROR: str | None = None
if _osmesa_missing():
    # None in sys.modules makes an import raise ImportError (the import system's documented
    # blocker); typeshed types the values as modules only
    sys.modules["mujoco.osmesa"] = None  # type: ignore[assignment]
    GL_BACKEND_ERROR = "MUJOCO_GL=osmesa, but the OSMesa library (libOSMesa.so) is not installed"

# mujoco-mjx imports its optional Warp backend on import and print()s both failures to stdout;
# this project runs MJX's JAX implementation, so Warp's absence is expected, not news.
WARP_ABSENT_LINES = frozenset(
    {"Failed to import warp: No module named 'warp'", "Failed to import mujoco_warp: No module named 'warp'"}
)


def _import_dropping_lines(module: str, dropped: frozenset[str]) -> None:
    """Imports `module`, passing on everything it prints to stdout except lines in `dropped`."""
    printed = io.StringIO()
    try:
        with contextlib.redirect_stdout(printed):
            importlib.import_module(module)
    finally:  # replayed even when the import fails
        for line in printed.getvalue().splitlines(keepends=True):
            if line.rstrip("\n") not in dropped:
                sys.stdout.write(line)


_import_dropping_lines("mujoco.mjx.warp", WARP_ABSENT_LINES)
