"""Rendering one MuJoCo camera into RGB, depth and world-frame points, with its intrinsics and pose."""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import torch

from lift3dvla.geometry import camera_intrinsics, camera_to_world, depth_to_world_points


@dataclass
class CameraFrame:
    """One render. rgb: (H, W, 3) uint8 or None; depth: (H, W) float32 metres; points: (H*W, 3) world
    frame, row-major pixel order; intrinsics: (3, 3); camera_to_world: (4, 4)."""

    rgb: np.ndarray | None
    depth: np.ndarray
    points: np.ndarray
    intrinsics: np.ndarray
    camera_to_world: np.ndarray


class MujocoCamera:
    """A named camera of a MuJoCo model, rendered offscreen (shadows, reflections, skybox off by default:
    about 6x faster RGB on CPU and nothing the policy needs)."""

    def __init__(
        self,
        model: mujoco.MjModel,
        name: str,
        height: int = 224,
        width: int = 224,
        plain_scene: bool = True,
    ) -> None:
        cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
        if cam_id < 0:
            names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
            raise ValueError(f"camera {name!r} is not in this model; available cameras: {names}")
        self.model, self.name, self.cam_id = model, name, cam_id
        self.height, self.width = height, width
        self.intrinsics = camera_intrinsics(float(model.cam_fovy[cam_id]), height, width).numpy()
        self._renderer = mujoco.Renderer(model, height=height, width=width)
        if plain_scene:
            for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION, mujoco.mjtRndFlag.mjRND_SKYBOX):
                self._renderer.scene.flags[flag] = 0

    def camera_to_world(self, data: mujoco.MjData) -> np.ndarray:
        """The camera's current pose (4, 4), from the simulator's cam_xpos / cam_xmat."""
        return camera_to_world(torch.from_numpy(data.cam_xpos[self.cam_id]), torch.from_numpy(data.cam_xmat[self.cam_id])).numpy()

    def render(self, data: mujoco.MjData, rgb: bool = True) -> CameraFrame:
        renderer = self._renderer
        renderer.update_scene(data, camera=self.cam_id)
        image = renderer.render().copy() if rgb else None
        renderer.enable_depth_rendering()
        renderer.update_scene(data, camera=self.cam_id)
        depth = renderer.render().astype(np.float32)
        renderer.disable_depth_rendering()
        pose = self.camera_to_world(data)
        points = depth_to_world_points(torch.from_numpy(depth)[None].double(), torch.from_numpy(self.intrinsics), torch.from_numpy(pose))
        return CameraFrame(image, depth, points[0].float().numpy(), self.intrinsics.astype(np.float32), pose.astype(np.float32))

    def close(self) -> None:
        self._renderer.close()
