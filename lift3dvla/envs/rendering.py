"""Headless MuJoCo rendering: pick the OpenGL backend before MuJoCo is first imported.

``MUJOCO_GL=egl`` is the fast path on GPU machines; where EGL cannot create a context (e.g. the
CPU machines here) we fall back to OSMesa (Debian's libosmesa6). A user's own MUJOCO_GL /
PYOPENGL_PLATFORM always win. The choice is written to ``os.environ`` so worker processes inherit
it without probing again.

Import order matters: once OSMesa (Mesa's llvmpipe) is set up, a *first* import of
``torch._dynamo`` (which loads Triton's own LLVM; building ``torch.optim.Adam`` triggers it)
segfaults the process. ``configure_rendering`` therefore imports ``torch._dynamo`` first.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys

log = logging.getLogger(__name__)

_EGL_PROBE = "import mujoco; c = mujoco.GLContext(8, 8); c.make_current(); c.free()"


def egl_works(timeout: float = 30.0) -> bool:
    """Whether MuJoCo can create an EGL context here (probed in a subprocess: a failing driver may crash)."""
    env = dict(os.environ, MUJOCO_GL="egl", PYOPENGL_PLATFORM="egl")
    try:
        result = subprocess.run(
            [sys.executable, "-c", _EGL_PROBE], env=env, capture_output=True, timeout=timeout
        )
    except (subprocess.TimeoutExpired, OSError):
        return False
    return result.returncode == 0


def configure_rendering() -> str:
    """Set MUJOCO_GL and PYOPENGL_PLATFORM (unless the user did) and return the backend in use."""
    import torch._dynamo  # noqa: F401  (must precede the first OSMesa context, see module docstring)

    backend = os.environ.get("MUJOCO_GL")
    if backend is None:
        backend = "egl" if egl_works() else "osmesa"
        os.environ["MUJOCO_GL"] = backend
        log.info("headless rendering: MUJOCO_GL=%s", backend)
    if backend in ("egl", "osmesa"):
        os.environ.setdefault("PYOPENGL_PLATFORM", backend)
    return backend
