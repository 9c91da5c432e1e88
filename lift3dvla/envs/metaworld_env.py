"""Any MetaWorld v3 task as a gymnasium env with world-frame point-cloud observations.

Observation dict (METHOD.md "Observation, action"):
    point_cloud      (num_points, 3) float32, world frame, inside the crop box
    point_rgb        (num_points, 3) uint8, only with point_colors=True
    rgb              (image_size, image_size, 3) uint8, only with rgb=True
    state            (4,) float32: end-effector xyz + gripper opening (MetaWorld obs[:4])
    intrinsics       (3, 3) float32 of the (primary) camera
    camera_to_world  (4, 4) float32 (primary) camera pose
    instruction      str, the task's language instruction (lift3dvla.envs.tasks.INSTRUCTIONS)
``camera`` names one camera or several, comma-separated (``"corner,corner2"``): every camera's depth
is lifted and cropped, the points of all are fused into one cloud before FPS, and the first camera
named is the primary one: its image is ``rgb``, its pose is ``camera_to_world`` (the lifted encoder's
camera-aligned front face) and its name is ``camera_name``'s first entry.

Actions are MetaWorld's 4-D (dx, dy, dz, grip) in [-1, 1]. Episodes truncate at ``max_steps``;
``info["success"]`` is reported at every step.

Seeding: ``reset(seed=s)`` reseeds MetaWorld's own generator and draws the task's initial state
(object and goal positions) from it, so a seed fixes the episode; ``reset()`` continues the stream.
The attributes ``task_name``, ``terminate_on_success`` and ``toggle_terminate_on_success`` are the
ones ``metaworld.evaluation.evaluation`` reads through a vector env.
"""

from __future__ import annotations

import string
from typing import Any

import gymnasium as gym
import metaworld
import mujoco
import numpy as np

from lift3dvla.envs.camera import MujocoCamera
from lift3dvla.envs.pointcloud import DEFAULT_CROP_BOX, DepthCrop, DepthView, fuse_views
from lift3dvla.envs.tasks import instruction, metaworld_name, resolve_tasks

STATE_DIM = 4
ACTION_DIM = 4
# MetaWorld's full observation: hand xyz, gripper, object 1 pose (xyz, quaternion), object 2 pose, the
# same 18 entries of the previous frame, goal xyz. Recorded as ``env_state`` for feature probes.
ENV_STATE_DIM = 39


def camera_names(camera: str | list[str] | tuple[str, ...]) -> list[str]:
    """``"corner,corner2"`` (or a list) -> ["corner", "corner2"]; ValueError for none or a repeated name."""
    names = [name.strip() for name in (camera.split(",") if isinstance(camera, str) else camera)]
    if not names or not all(names):
        raise ValueError(f"camera must name one camera or several, comma-separated (e.g. 'corner,corner2'), got {camera!r}")
    repeated = sorted({name for name in names if names.count(name) > 1})
    if repeated:
        raise ValueError(f"camera names {', '.join(repeated)} more than once in {camera!r}; name each camera once")
    return names


def _unbounded(shape: tuple[int, ...]) -> gym.spaces.Box:
    return gym.spaces.Box(-np.inf, np.inf, shape=shape, dtype=np.float32)


class MetaWorldPointCloudEnv(gym.Env):
    """One MetaWorld v3 task (``"drawer-open"`` or ``"drawer-open-v3"``) seen by one camera or several."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 80}  # MetaWorld: 5 substeps of 2.5 ms

    def __init__(
        self,
        task: str,
        camera: str = "corner",
        image_size: int = 224,
        num_points: int = 1024,
        crop_min: tuple[float, float, float] = DEFAULT_CROP_BOX[0],
        crop_max: tuple[float, float, float] = DEFAULT_CROP_BOX[1],
        rgb: bool = False,
        point_colors: bool = False,
        max_steps: int = 200,
        seed: int | None = None,
        render_mode: str | None = None,
    ) -> None:
        self.task = resolve_tasks([task])[0]
        if num_points < 1:
            raise ValueError(f"num_points must be >= 1, got {num_points}")
        if max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        names = camera_names(camera)
        self._crops = [DepthCrop(crop_min, crop_max) for _ in names]  # one per camera: each caches its rays
        self._crop = self._crops[0]
        self.num_points, self.max_steps, self.render_mode = num_points, max_steps, render_mode
        self.crop_min, self.crop_max = self._crop.crop_min, self._crop.crop_max
        self.rgb, self.point_colors = rgb, point_colors
        self.instruction = instruction(self.task)
        name = metaworld_name(self.task)
        # Constructed with a fixed seed so MetaWorld's constructor leaves the global numpy RNG as it was.
        self.metaworld_env = metaworld.env_dict.ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{name}-goal-observable"](seed=0)
        # Draw each episode's initial state from the env's own seeded generator instead of a frozen one.
        self.metaworld_env._freeze_rand_vec = False
        self.metaworld_env.seeded_rand_vec = True
        self.metaworld_env.max_path_length = max_steps
        # metaworld.evaluation maps this class name back to the task.
        self.task_name = metaworld.env_dict.ALL_V3_ENVIRONMENTS[name].__name__
        self.terminate_on_success = False
        self.cameras: list[MujocoCamera] = []
        try:
            for name in names:
                self.cameras.append(MujocoCamera(self.metaworld_env.model, name, image_size, image_size))
        except ValueError:
            for opened in self.cameras:
                opened.close()
            raise
        self.camera = self.cameras[0]  # the primary camera
        self.camera_name, self.image_size = ",".join(names), image_size
        self._initial_seed = seed
        self._steps = 0
        self.last_raw_obs: np.ndarray | None = None

        spaces = {
            "point_cloud": gym.spaces.Box(
                np.broadcast_to(np.float32(self.crop_min), (num_points, 3)),
                np.broadcast_to(np.float32(self.crop_max), (num_points, 3)),
                dtype=np.float32,
            ),
            "state": _unbounded((STATE_DIM,)),
            "intrinsics": _unbounded((3, 3)),
            "camera_to_world": _unbounded((4, 4)),
            # The task's language instruction, for language-conditioned policies.
            "instruction": gym.spaces.Text(max_length=512, charset=string.printable),
        }
        if point_colors:
            spaces["point_rgb"] = gym.spaces.Box(0, 255, (num_points, 3), dtype=np.uint8)
        if rgb:
            spaces["rgb"] = gym.spaces.Box(0, 255, (image_size, image_size, 3), dtype=np.uint8)
        self.observation_space = gym.spaces.Dict(spaces)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,), dtype=np.float32)

    def toggle_terminate_on_success(self, on: bool) -> None:
        """End episodes (terminated=True) at the first success, as MetaWorld's evaluation wants."""
        self.terminate_on_success = bool(on)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        if seed is None and self._initial_seed is not None:
            seed, self._initial_seed = self._initial_seed, None
        if seed is None and self.last_raw_obs is None:
            # Unseeded first reset: fresh entropy, as gymnasium envs do.
            seed = int(np.random.SeedSequence().generate_state(1)[0])
        if seed is not None:
            self.metaworld_env.seed(seed)
        self.last_raw_obs, _ = self.metaworld_env.reset()
        # MetaWorld moves the goal sites after its last forward pass, so without this the first frame
        # shows the previous episode's goal (reach's goal sphere). mj_forward does not step: trajectories
        # agree with those before this fix to 1e-9 (the solver's warm start).
        mujoco.mj_forward(self.metaworld_env.model, self.metaworld_env.data)
        self._steps = 0
        obs, crop_count = self._observe()
        return obs, {"success": False, "crop_count": crop_count, "seed": seed}

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict[str, Any]]:
        if self.last_raw_obs is None:
            raise RuntimeError("call reset() before step()")
        raw, reward, _, _, info = self.metaworld_env.step(np.asarray(action, dtype=np.float32))
        self.last_raw_obs = raw
        self._steps += 1
        success = bool(info["success"])
        obs, crop_count = self._observe()
        info = {**info, "success": success, "crop_count": crop_count}
        return obs, float(reward), self.terminate_on_success and success, self._steps >= self.max_steps, info

    def _observe(self) -> tuple[dict[str, np.ndarray], int]:
        data = self.metaworld_env.data
        views, image = [], None
        for camera in self.cameras:
            rendered, depth = camera.render_images(data, rgb=self.point_colors or (self.rgb and camera is self.camera))
            image = rendered if camera is self.camera else image
            colors = rendered.reshape(-1, 3) if self.point_colors else None
            views.append(DepthView(depth, *camera.world_rays(camera.camera_to_world(data)), colors))
        # Only the pixels inside the crop box are lifted to world points (see DepthCrop); all cameras' points
        # are fused before FPS.
        cloud = fuse_views(views, self._crops, self.num_points, colors=self.point_colors)
        obs = {
            "point_cloud": cloud.points,
            "state": self.last_raw_obs[:STATE_DIM].astype(np.float32),
            "intrinsics": self.camera.intrinsics.astype(np.float32),
            "camera_to_world": self.camera.camera_to_world(data).copy(),
            "instruction": self.instruction,
        }
        if self.point_colors:
            obs["point_rgb"] = cloud.colors
        if self.rgb:
            obs["rgb"] = image
        return obs, cloud.source_count

    def camera_parameters(self) -> list[dict]:
        """Every camera's name, image size, intrinsics (3, 3) and camera-to-world pose (4, 4) (MuJoCo
        convention), primary first, as plain lists (a store's ``cameras`` attribute)."""
        data = self.metaworld_env.data
        return [
            {
                "name": camera.name,
                "height": camera.height,
                "width": camera.width,
                "intrinsics": camera.intrinsics.tolist(),
                "camera_to_world": camera.camera_to_world(data).tolist(),
            }
            for camera in self.cameras
        ]

    def render_views(self, rgb: bool = True) -> list:
        """A fresh render of every camera (``CameraFrame``: rgb, depth in metres, points, intrinsics,
        pose), primary first: the raw RGB-D of the current state, e.g. to write an import file."""
        return [camera.render(self.metaworld_env.data, rgb=rgb) for camera in self.cameras]

    def render(self) -> np.ndarray | None:
        """The camera's current RGB image (H, W, 3) uint8 with render_mode="rgb_array", else None."""
        if self.render_mode != "rgb_array":
            return None
        return self.camera.render_images(self.metaworld_env.data, rgb=True)[0]

    def close(self) -> None:
        for camera in self.cameras:
            camera.close()
        self.metaworld_env.close()
