"""MetaWorld environments with world-frame point-cloud observations.

Importing this package picks the headless rendering backend (and imports ``torch._dynamo``)
before MuJoCo loads; see ``rendering.py`` for why the order matters. Any module that imports
mujoco or metaworld lives in this package, so that order holds in every process.
"""

from lift3dvla.envs.rendering import configure_rendering

configure_rendering()

from lift3dvla.envs.camera import CameraFrame, MujocoCamera  # noqa: E402
from lift3dvla.envs.factory import make_env, make_vector_env  # noqa: E402
from lift3dvla.envs.metaworld_env import ACTION_DIM, STATE_DIM, MetaWorldPointCloudEnv  # noqa: E402
from lift3dvla.envs.pointcloud import DEFAULT_CROP_BOX, EmptyCropError, sample_cloud  # noqa: E402
from lift3dvla.envs.tasks import (  # noqa: E402
    ALL_TASKS,
    EVAL_SEED_OFFSET,
    INSTRUCTIONS,
    PAPER13,
    instruction,
    resolve_tasks,
)

__all__ = [
    "ACTION_DIM",
    "ALL_TASKS",
    "CameraFrame",
    "DEFAULT_CROP_BOX",
    "EVAL_SEED_OFFSET",
    "EmptyCropError",
    "INSTRUCTIONS",
    "MetaWorldPointCloudEnv",
    "MujocoCamera",
    "PAPER13",
    "STATE_DIM",
    "configure_rendering",
    "instruction",
    "make_env",
    "make_vector_env",
    "resolve_tasks",
    "sample_cloud",
]
