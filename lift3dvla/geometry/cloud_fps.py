"""Exact farthest point sampling of one cloud (numpy in, numpy out), pruned by a grid of cells: the
CPU path of ``farthest_point_sample`` (the tokenizer, cloud by cloud) and of collection and import.

Vanilla FPS updates every point's distance to the picked set at every pick: k * N updates (1024 picks
from the ~7500 cropped points of a MetaWorld frame: 7.7 M). After the first picks most points are far
closer to the set than to the newest pick, so their distance cannot change. The points are bucketed
into cells of about 32 points with their bounding boxes; a cell is skipped when the box's lower bound
on the squared distance to the new pick exceeds the largest distance held in the cell, with a margin of
1e-6 relative, far above float32 rounding of the three-term sum (~3e-7). Every distance that can
change is updated with the same float32 arithmetic as the batched torch loop
(``lift3dvla.geometry.sampling.farthest_point_sample_loop``, the accelerators' path),
and the next pick is the largest distance with ties to the lowest index (torch's ``argmax``), so both
return the same sequence, exact ties and repeated points included (tests check it on rendered frames,
random clouds and clouds of duplicates). On a MetaWorld frame (1024 of ~7500 points): ~1.6 ms
against ~19 ms for fpsample's vanilla FPS (``benchmarks/collect.py``); the tokenizer's 128 of 1024
for a batch of 32: ~8 ms against ~27 ms for the batched torch loop (``benchmarks/geometry.py``).
"""

from __future__ import annotations

import numba
import numpy as np

_POINTS_PER_CELL = 32
_MAX_CELLS_PER_AXIS = 64


def farthest_point_indices(points: np.ndarray, num_samples: int, start_index: int = 0) -> np.ndarray:
    """Farthest point sampling of one cloud from ``start_index``. points: (N, 3), N >= num_samples ->
    (num_samples,) int64 distinct indices: the sequence ``farthest_point_sample`` picks."""
    n = points.shape[0] if points.ndim == 2 else 0
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got shape {tuple(points.shape)}")
    if not 1 <= num_samples <= n:
        raise ValueError(f"num_samples must be in [1, N={n}] (the cloud's point count), got {num_samples}")
    if not 0 <= start_index < n:
        raise ValueError(f"start_index must be in [0, {n}), got {start_index}")
    if not np.isfinite(points).all():
        raise ValueError("points hold NaN or inf")
    return grid_fps(np.ascontiguousarray(points, dtype=np.float32), num_samples, start_index)


@numba.njit(cache=True)
def _cells(points: np.ndarray) -> np.ndarray:
    """Each point's cell in a regular grid over the cloud's bounds, about _POINTS_PER_CELL per cell."""
    n = points.shape[0]
    low = np.empty(3)
    extent = np.empty(3)
    for axis in range(3):
        low[axis] = points[:, axis].min()
        extent[axis] = max(points[:, axis].max() - low[axis], 1e-9)
    side = (extent[0] * extent[1] * extent[2] / max(1.0, n / _POINTS_PER_CELL)) ** (1.0 / 3.0)
    dims = np.empty(3, np.int64)
    for axis in range(3):
        dims[axis] = max(1, min(_MAX_CELLS_PER_AXIS, int(np.ceil(extent[axis] / side))))
    cell = np.empty(n, np.int64)
    for i in range(n):
        flat = 0
        for axis in range(3):
            j = int((points[i, axis] - low[axis]) / extent[axis] * dims[axis])
            flat = flat * dims[axis] + min(max(j, 0), dims[axis] - 1)
        cell[i] = flat
    return cell


@numba.njit(cache=True)
def _cell_max(dist: np.ndarray, begin: int, end: int) -> tuple[np.float32, int]:
    """The largest distance in rows [begin, end) and its first row."""
    best, row = np.float32(-np.inf), begin
    for r in range(begin, end):
        if dist[r] > best:
            best, row = dist[r], r
    return best, row


@numba.njit(cache=True)
def grid_fps(points: np.ndarray, num_samples: int, start_index: int) -> np.ndarray:
    """``farthest_point_indices`` without its checks, for callers that made them: points (N, 3)
    C-contiguous float32, finite; 1 <= num_samples <= N; 0 <= start_index < N."""
    n = points.shape[0]
    # Rows sorted by cell, stably: within a cell rows keep the points' order, so a cell's first maximum is
    # its lowest-index one.
    cell = _cells(points)
    order = np.argsort(cell, kind="mergesort")
    cell_of_row = cell[order]
    row_of_point = np.empty(n, np.int64)
    row_of_point[order] = np.arange(n)
    sorted_points = points[order]
    starts = np.flatnonzero(np.concatenate((np.ones(1, np.bool_), cell_of_row[1:] != cell_of_row[:-1])))
    bounds = np.append(starts, n)
    num_cells = starts.shape[0]
    box_low = np.empty((num_cells, 3))
    box_high = np.empty((num_cells, 3))
    for c in range(num_cells):
        for axis in range(3):
            box_low[c, axis] = sorted_points[bounds[c] : bounds[c + 1], axis].min()
            box_high[c, axis] = sorted_points[bounds[c] : bounds[c + 1], axis].max()

    dist = np.full(n, np.inf, np.float32)
    cell_max = np.full(num_cells, np.inf, np.float32)
    cell_argmax = bounds[:-1].copy()
    picked = np.empty(num_samples, np.int64)
    latest = start_index
    for i in range(num_samples):
        picked[i] = latest
        row = row_of_point[latest]
        px, py, pz = sorted_points[row, 0], sorted_points[row, 1], sorted_points[row, 2]
        for c in range(num_cells):
            gap2 = 0.0
            for axis in range(3):
                coordinate = np.float64(sorted_points[row, axis])
                gap = max(box_low[c, axis] - coordinate, 0.0, coordinate - box_high[c, axis])
                gap2 += gap * gap
            if gap2 * (1.0 - 1e-6) > cell_max[c]:
                continue  # no distance in this cell can shrink
            for r in range(bounds[c], bounds[c + 1]):
                dx, dy, dz = sorted_points[r, 0] - px, sorted_points[r, 1] - py, sorted_points[r, 2] - pz
                d = dx * dx + dy * dy + dz * dz
                if d < dist[r]:
                    dist[r] = d
            cell_max[c], cell_argmax[c] = _cell_max(dist, bounds[c], bounds[c + 1])
        # Never pick a point twice, even among duplicates (as farthest_point_sample's -1).
        dist[row] = -1.0
        c = np.searchsorted(bounds, row, side="right") - 1
        if cell_argmax[c] == row:
            cell_max[c], cell_argmax[c] = _cell_max(dist, bounds[c], bounds[c + 1])
        best, latest = np.float32(-np.inf), n
        for c in range(num_cells):
            index = order[cell_argmax[c]]
            if cell_max[c] > best or (cell_max[c] == best and index < latest):
                best, latest = cell_max[c], index
    return picked
