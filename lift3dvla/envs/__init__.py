"""MetaWorld environments with world-frame point-cloud observations.

Importing this package picks the headless rendering backend (and imports ``torch._dynamo``)
before MuJoCo loads; see ``rendering.py`` for why the order matters.
"""

from lift3dvla.envs.rendering import configure_rendering

configure_rendering()

from lift3dvla.envs.camera import CameraFrame, MujocoCamera  # noqa: E402

__all__ = ["CameraFrame", "MujocoCamera", "configure_rendering"]
