"""2D model lifting: 3D token centres read the encoder's 2D positional-embedding grid through the six
faces of a virtual cube (the paper's "virtual planes", Sec. 2D Model-lifting Strategy, Eq. PE_3D).

Centres are expressed in the cube's axes (camera-aligned: right, up, towards the camera; or the world
axes for Lift3D's fixed view), normalised into [-1, 1] on each axis by the workspace box seen along
those axes, projected orthographically onto each face, and the grid is sampled bilinearly there
(coordinates clamped, never wrapped). PE_3D is the mean over the faces.

Face orientation (``faces``). An orthographic projection gives opposite faces the same point; what
differs is only how each face's 2D frame is laid on the grid.
- "consistent" (default): the front, right and top faces are read as seen from outside, and each
  opposite face reads its plane as its counterpart does (as if seen through the cube). Every odd
  component of every axis survives the mean, so PE_3D(x, y, z) != PE_3D(x, y, -z).
- "outside": every face seen from outside, as a picture of a cube would be. Opposite faces are then
  mirror images, and the mean over a mirrored pair cancels every odd component of the one axis both
  mirror: PE_3D is even in the depth axis for any grid, and since tokens carry only offsets from
  their centres, the encoder cannot tell front from back. Kept to reproduce results measured with it.
What no orientation can give: a *linear* read-out of all three axes. For any grid g shared by the
faces and centres uniform in the cube, the best linear approximation of g(u, v) on every face is the
same a*u + b*v, so the linear part of any linear read-out of PE_3D lies in the span of two fixed
functionals (sum of u's and sum of v's): the R^2 of linear probes for x, y and z add up to at most 2.
A nonlinear read-out (the ViT's MLPs) recovers all three (tests/test_encoder.py).
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

FrontView = Literal["camera", "fixed"]
FaceOrientation = Literal["consistent", "outside"]
FACES = ("front", "back", "right", "left", "top", "bottom")
FACE_ORIENTATIONS = ("consistent", "outside")


def face_coordinates(cube: torch.Tensor, faces: FaceOrientation = "consistent") -> torch.Tensor:
    """Orthographic projection onto the cube's faces (see the module docstring for ``faces``).

    cube: (..., 3) in [-1, 1]^3 with axes (right, up, towards the viewer) -> (..., 6, 2) as (u, v)
    in the order of ``FACES``. The front face faces the viewer and reads (right, up); the right face,
    seen from outside with "up" = +y, reads (-z, y); the top face, seen from above with the far side
    up, reads (x, -z). "consistent": back, left and bottom read as front, right and top; "outside":
    they are seen from outside, i.e. mirrored.
    """
    if faces not in FACE_ORIENTATIONS:
        raise ValueError(f"faces must be one of {FACE_ORIENTATIONS}, got {faces!r}")
    x, y, z = cube.unbind(-1)
    if faces == "consistent":
        uv = [(x, y), (x, y), (-z, y), (-z, y), (x, -z), (x, -z)]
    else:
        uv = [(x, y), (-x, y), (-z, y), (z, y), (x, -z), (x, z)]
    return torch.stack([torch.stack(pair, -1) for pair in uv], dim=-2)


class VirtualPlaneEmbedding(nn.Module):
    """Positional embeddings for 3D points from a 2D grid. No parameters of its own.

    workspace_min / workspace_max: the world box the centres live in (the data's crop box).
    front_view: "camera" aligns the front face with the observation camera (needs ``camera_to_world``),
    "fixed" uses the world axes whatever the camera (Lift3D).
    faces: how each face's 2D frame lies on the grid, "consistent" or "outside" (module docstring).
    """

    def __init__(
        self,
        workspace_min: tuple[float, float, float],
        workspace_max: tuple[float, float, float],
        front_view: FrontView = "camera",
        faces: FaceOrientation = "consistent",
    ) -> None:
        super().__init__()
        if front_view not in ("camera", "fixed"):
            raise ValueError(f"front_view must be 'camera' or 'fixed', got {front_view!r}")
        if faces not in FACE_ORIENTATIONS:
            raise ValueError(f"faces must be one of {FACE_ORIENTATIONS}, got {faces!r}")
        self.faces = faces
        lo, hi = torch.tensor(workspace_min, dtype=torch.float32), torch.tensor(workspace_max, dtype=torch.float32)
        if lo.shape != (3,) or hi.shape != (3,) or not bool((lo < hi).all()):
            raise ValueError(f"workspace_min/max must be xyz triples with min < max, got {workspace_min}, {workspace_max}")
        self.front_view = front_view
        self.register_buffer("center", (lo + hi) / 2, persistent=False)
        self.register_buffer("half_extent", (hi - lo) / 2, persistent=False)

    def cube_axes(self, batch: int, camera_to_world: torch.Tensor | None) -> torch.Tensor:
        """(B, 3, 3) whose columns are the cube's right, up and towards-viewer axes in world coordinates."""
        if self.front_view == "fixed":
            return torch.eye(3, device=self.center.device).expand(batch, 3, 3)
        if camera_to_world is None:
            raise ValueError("front_view='camera' needs camera_to_world (B, 4, 4); pass it or use front_view='fixed'")
        if camera_to_world.shape[-2:] != (4, 4):
            raise ValueError(f"camera_to_world must have shape (B, 4, 4), got {tuple(camera_to_world.shape)}")
        # MuJoCo camera axes: x right, y up, z pointing back towards the viewer.
        return camera_to_world[..., :3, :3].float().expand(batch, 3, 3)

    def cube_coordinates(self, centers: torch.Tensor, camera_to_world: torch.Tensor | None = None) -> torch.Tensor:
        """centers: (B, G, 3) world -> (B, G, 3) in the cube's axes, in [-1, 1]."""
        axes = self.cube_axes(centers.shape[0], camera_to_world)  # B 3 3
        # Half extents of the workspace box seen along the cube's axes (its bounding box there).
        half = (axes.abs() * self.half_extent[None, :, None]).sum(1)  # B 3
        local = (centers.float() - self.center) @ axes  # B G 3
        return (local / half[:, None]).clamp(-1, 1)

    def face_embeddings(
        self, centers: torch.Tensor, grid: torch.Tensor, camera_to_world: torch.Tensor | None = None
    ) -> torch.Tensor:
        """centers: (B, G, 3), grid: (D, h, w) -> per-face embeddings (B, G, 6, D)."""
        batch, groups, _ = centers.shape
        uv = face_coordinates(self.cube_coordinates(centers, camera_to_world), self.faces)  # B G 6 2
        # grid_sample: x indexes columns left->right, y indexes rows top->bottom, so y = -v.
        sample_at = torch.stack([uv[..., 0], -uv[..., 1]], -1).reshape(1, batch * groups * 6, 1, 2)
        out = F.grid_sample(grid[None].to(sample_at.dtype), sample_at, mode="bilinear", padding_mode="border", align_corners=True)
        return out[0, :, :, 0].t().reshape(batch, groups, 6, grid.shape[0]).to(grid.dtype)

    def forward(self, centers: torch.Tensor, grid: torch.Tensor, camera_to_world: torch.Tensor | None = None) -> torch.Tensor:
        """centers: (B, G, 3), grid: (D, h, w), camera_to_world: (B, 4, 4) -> PE_3D (B, G, D)."""
        return self.face_embeddings(centers, grid, camera_to_world).mean(dim=2)
