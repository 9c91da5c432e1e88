"""Rendering one MuJoCo camera into RGB, depth and world-frame points, with its intrinsics and pose.

One OpenGL pass gives both images: the colour and depth buffers of a single ``mjr_render`` are read
together. With multisampling off (part of the plain scene) that depth equals MuJoCo's own
segmentation-mode depth pass exactly, and the whole frame costs about a third of mujoco.Renderer's
separate RGB and depth renders on the CPU (OSMesa / llvmpipe).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import torch

from lift3dvla.envs.pointcloud import camera_rays
from lift3dvla.geometry import camera_intrinsics, camera_to_world

_PLAIN_FLAGS = (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION, mujoco.mjtRndFlag.mjRND_SKYBOX)


@dataclass
class CameraFrame:
    """One render. rgb: (H, W, 3) uint8 or None; depth: (H, W) float32 metres; points: (H*W, 3) world
    frame, row-major pixel order; intrinsics: (3, 3); camera_to_world: (4, 4)."""

    rgb: np.ndarray | None
    depth: np.ndarray
    points: np.ndarray
    intrinsics: np.ndarray
    camera_to_world: np.ndarray


def linear_depth(zbuffer: np.ndarray, model: mujoco.MjModel) -> np.ndarray:
    """Metric depth (H, W) float32 from MuJoCo's reversed-Z depth buffer (mjDEPTH_ZEROFAR).

    Same arithmetic as mujoco.Renderer: the projection constants in float32 as glFrustum computes
    them, the inversion in float64 (float32 loses millimetres at the far plane).
    """
    extent = model.stat.extent
    znear = np.float32(model.vis.map.znear * extent)
    zfar = np.float32(model.vis.map.zfar * extent)
    c_coef = -(zfar + znear) / (zfar - znear)
    d_coef = -(np.float32(2) * zfar * znear) / (zfar - znear)
    c_coef = np.float32(-0.5) * c_coef - np.float32(0.5)  # reversed-Z form of the projection
    d_coef = np.float32(-0.5) * d_coef
    return (d_coef / (zbuffer.astype(np.float64) + c_coef)).astype(np.float32)


class MujocoCamera:
    """A named camera of a MuJoCo model, rendered offscreen.

    ``plain_scene`` (default) turns shadows, reflections, skybox and multisampling off: about 6x
    faster RGB on CPU, nothing the policy needs, and depth that is exact at every pixel centre.
    """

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
        if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
            raise ValueError(
                f"image size {height}x{width} exceeds the model's offscreen buffer "
                f"{model.vis.global_.offheight}x{model.vis.global_.offwidth}"
            )
        self.model, self.name, self.cam_id = model, name, cam_id
        self.height, self.width = height, width
        self.intrinsics = camera_intrinsics(float(model.cam_fovy[cam_id]), height, width).numpy()
        self._gl = mujoco.GLContext(width, height)
        self._gl.make_current()
        # The offscreen buffer's sample count is read from the model when the context is made;
        # set it for this context only and leave the model as it was.
        offsamples = model.vis.quality.offsamples
        if plain_scene:
            model.vis.quality.offsamples = 0
        try:
            self._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
        finally:
            model.vis.quality.offsamples = offsamples
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._context)
        self._context.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scene = mujoco.MjvScene(model, maxgeom=10000)
        if plain_scene:
            for flag in _PLAIN_FLAGS:
                self._scene.flags[flag] = 0
        self._option = mujoco.MjvOption()
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._camera.fixedcamid = cam_id
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._pose: tuple[bytes, np.ndarray] | None = None
        self._rays: tuple[bytes, np.ndarray, np.ndarray] | None = None

    def camera_to_world(self, data: mujoco.MjData) -> np.ndarray:
        """The camera's current pose (4, 4) float32, from the simulator's cam_xpos / cam_xmat (cached
        while they do not change: MetaWorld's cameras are fixed)."""
        xpos, xmat = data.cam_xpos[self.cam_id], data.cam_xmat[self.cam_id]
        key = xpos.tobytes() + xmat.tobytes()
        if self._pose is None or self._pose[0] != key:
            pose = camera_to_world(torch.from_numpy(xpos), torch.from_numpy(xmat)).numpy().astype(np.float32)
            self._pose = (key, pose)
        return self._pose[1]

    def render_images(self, data: mujoco.MjData, rgb: bool = True) -> tuple[np.ndarray | None, np.ndarray]:
        """One render pass -> (rgb (H, W, 3) uint8 or None, depth (H, W) float32 metres), row 0 at the top."""
        if self._context is None:
            raise RuntimeError(f"camera {self.name!r} is closed")
        self._gl.make_current()
        mujoco.mjv_updateScene(self.model, data, self._option, None, self._camera, mujoco.mjtCatBit.mjCAT_ALL.value, self._scene)
        mujoco.mjr_render(self._rect, self._scene, self._context)
        image = np.empty((self.height, self.width, 3), dtype=np.uint8) if rgb else None
        zbuffer = np.empty((self.height, self.width), dtype=np.float32)
        mujoco.mjr_readPixels(image, zbuffer, self._rect, self._context)
        # OpenGL's rows start at the bottom of the image.
        return (None if image is None else np.ascontiguousarray(image[::-1])), linear_depth(zbuffer[::-1], self.model)

    def world_rays(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-pixel world-frame offsets at unit depth (H*W, 3) and the camera origin (3,), so that a
        pixel at depth d lies at origin + d * ray. Cached (the same arrays) while the pose is the same."""
        key = pose.tobytes()
        if self._rays is None or self._rays[0] != key:
            self._rays = (key, *camera_rays(self.intrinsics, pose, self.height, self.width))
        return self._rays[1], self._rays[2]

    def render(self, data: mujoco.MjData, rgb: bool = True) -> CameraFrame:
        image, depth = self.render_images(data, rgb)
        pose = self.camera_to_world(data)
        # depth_to_world_points is linear in depth: R (d r) + t = d (R r) + t, so one multiply-add per
        # pixel with cached rays gives the same points at a fraction of the cost.
        rays, origin = self.world_rays(pose)
        points = depth.reshape(-1, 1) * rays + origin
        return CameraFrame(image, depth, points, self.intrinsics.astype(np.float32), pose.copy())

    def close(self) -> None:
        if self._context is not None:
            self._gl.make_current()
            self._context.free()
            self._context = None
            self._gl.free()
