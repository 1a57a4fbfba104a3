"""Choose MuJoCo's headless OpenGL backend before `mujoco` is first imported (it reads MUJOCO_GL at import).

Order: the user's MUJOCO_GL (or the backend PYOPENGL_PLATFORM already names), else EGL, else OSMesa, found by
looking for the shared library. With none found MUJOCO_GL is left alone: physics still runs, and creating a
renderer raises an error that says what to install.
"""

from __future__ import annotations

import ctypes.util
import os
import sys

_LIBS = (("egl", "EGL"), ("osmesa", "OSMesa"))


def select_gl_backend() -> str:
    """Set MUJOCO_GL (if unset and mujoco not yet imported) and return the backend in effect ('' if none)."""
    current = os.environ.get("MUJOCO_GL", "").strip().lower()
    if current or "mujoco" in sys.modules:
        return current
    platform = os.environ.get("PYOPENGL_PLATFORM", "").strip().lower()
    for backend, lib in _LIBS:
        if platform and platform != backend:
            continue  # PyOpenGL is pinned to another platform; mujoco would refuse this backend
        if ctypes.util.find_library(lib):
            os.environ["MUJOCO_GL"] = backend
            return backend
    return ""
