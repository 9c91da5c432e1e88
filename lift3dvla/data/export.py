"""Point clouds to PLY files, for a look in MeshLab, CloudCompare or Blender."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import trimesh


def export_ply(point_cloud, path: str | os.PathLike, colors=None) -> Path:
    """Write points (N, 3) and optional colours (N, 3) uint8 (or floats in [0, 1]) as a PLY file."""
    points = np.asarray(point_cloud, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"point_cloud must have shape (N, 3), got {points.shape}")
    if colors is not None:
        colors = np.asarray(colors)
        if colors.shape != points.shape:
            raise ValueError(f"colors must have shape {points.shape} like the points, got {colors.shape}")
        if colors.dtype.kind == "f":
            colors = np.round(np.clip(colors, 0.0, 1.0) * 255)
        colors = colors.astype(np.uint8)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    trimesh.PointCloud(points, colors=colors).export(path)
    return path
