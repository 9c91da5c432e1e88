"""Exact farthest point sampling of one cloud (numpy in, numpy out), pruned by a k-d tree: the CPU
path of ``farthest_point_sample`` (the tokenizer, cloud by cloud) and of collection and import.

Vanilla FPS updates every point's distance to the picked set at every pick: k * N updates (1024 picks
from the ~7500 cropped points of a MetaWorld frame: 7.7 M). After the first picks most points are far
closer to the set than to the newest pick, so their distance cannot change. The points go into a
midpoint k-d tree (leaves of at most 64 points) with each node's bounding box and the largest distance
held below it; a pick walks down from the root and skips a node when the box's lower bound on the
squared distance to the pick exceeds that largest distance, with a margin of 1e-6 relative, far above
float32 rounding of the three-term sum (~3e-7). A grid of cells did the same with one level: MetaWorld's
points lie on surfaces, so most cells were empty and the rest held ~160 points (up to 800), and every
pick scanned all cells. Every distance that can change is updated with the same float32 arithmetic as
the batched torch loop (``lift3dvla.geometry.sampling.farthest_point_sample_loop``, the accelerators'
path), and the next pick is the largest distance with ties to the lowest index (torch's ``argmax``), so
both return the same sequence, exact ties and repeated points included (tests check it on rendered
frames, random clouds and clouds of duplicates). On MetaWorld frames (1024 of ~7500 points) the tree
takes ~0.6 of the grid's time, and ~0.7 on the tokenizer's 128 of 1024 (2026-12-21, same run).
"""

from __future__ import annotations

import numba
import numpy as np

_LEAF_SIZE = 64  # 16 to 96 measured on MetaWorld frames and the tokenizer's clouds: 64 is fastest on both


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
    return tree_fps(np.ascontiguousarray(points, dtype=np.float32), num_samples, start_index)


@numba.njit(cache=True)
def _build_tree(points: np.ndarray, leaf_size: int):
    """A midpoint k-d tree: the coordinates (xs, ys, zs) and original index of every row, rows grouped
    by node; per node its rows [begin, end), first child (the second is first + 1; -1 for a leaf) and
    bounding box (low, high). Nodes are numbered in pre-order, so a child's number is above its parent's."""
    n = points.shape[0]
    xs = np.ascontiguousarray(points[:, 0])
    ys = np.ascontiguousarray(points[:, 1])
    zs = np.ascontiguousarray(points[:, 2])
    index = np.arange(n)
    max_nodes = 2 * n  # a node splits only with two non-empty sides: at most 2n - 1 nodes
    begin = np.empty(max_nodes, np.int64)
    end = np.empty(max_nodes, np.int64)
    first_child = np.empty(max_nodes, np.int64)
    low = np.empty((max_nodes, 3))
    high = np.empty((max_nodes, 3))
    stack = np.empty(max_nodes, np.int64)
    spill_x, spill_y, spill_z = np.empty(n, np.float32), np.empty(n, np.float32), np.empty(n, np.float32)
    spill_index = np.empty(n, np.int64)
    begin[0], end[0], first_child[0] = 0, n, -1
    low[0, 0], low[0, 1], low[0, 2] = xs.min(), ys.min(), zs.min()
    high[0, 0], high[0, 1], high[0, 2] = xs.max(), ys.max(), zs.max()
    count, top = 1, 0
    stack[0] = 0
    while top >= 0:
        node = stack[top]
        top -= 1
        b, e = begin[node], end[node]
        axis = 0
        for a in range(1, 3):
            if high[node, a] - low[node, a] > high[node, axis] - low[node, axis]:
                axis = a
        split = np.float32(0.5 * (low[node, axis] + high[node, axis]))
        if e - b <= leaf_size or not low[node, axis] < split:  # small enough, or all points the same
            continue
        keys = xs if axis == 0 else (ys if axis == 1 else zs)
        # A stable partition: both sides keep the points' order, so a leaf's rows are in index order and
        # its first maximum is its lowest-index one. The children's boxes are taken on the way.
        inf = np.float32(np.inf)
        lx0 = ly0 = lz0 = lx1 = ly1 = lz1 = inf
        hx0 = hy0 = hz0 = hx1 = hy1 = hz1 = -inf
        front, spilled = b, 0
        for r in range(b, e):
            x, y, z, k = xs[r], ys[r], zs[r], index[r]
            if keys[r] < split:
                lx0, ly0, lz0 = min(lx0, x), min(ly0, y), min(lz0, z)
                hx0, hy0, hz0 = max(hx0, x), max(hy0, y), max(hz0, z)
                xs[front], ys[front], zs[front], index[front] = x, y, z, k
                front += 1
            else:
                lx1, ly1, lz1 = min(lx1, x), min(ly1, y), min(lz1, z)
                hx1, hy1, hz1 = max(hx1, x), max(hy1, y), max(hz1, z)
                spill_x[spilled], spill_y[spilled], spill_z[spilled], spill_index[spilled] = x, y, z, k
                spilled += 1
        xs[front:e], ys[front:e], zs[front:e] = spill_x[:spilled], spill_y[:spilled], spill_z[:spilled]
        index[front:e] = spill_index[:spilled]
        begin[count], end[count], begin[count + 1], end[count + 1] = b, front, front, e
        first_child[count] = first_child[count + 1] = -1
        low[count, 0], low[count, 1], low[count, 2] = lx0, ly0, lz0
        high[count, 0], high[count, 1], high[count, 2] = hx0, hy0, hz0
        low[count + 1, 0], low[count + 1, 1], low[count + 1, 2] = lx1, ly1, lz1
        high[count + 1, 0], high[count + 1, 1], high[count + 1, 2] = hx1, hy1, hz1
        first_child[node] = count
        stack[top + 1] = count + 1  # the first child is popped next: pre-order
        stack[top + 2] = count
        top += 2
        count += 2
    return xs, ys, zs, index, begin[:count], end[:count], first_child[:count], low[:count], high[:count]


@numba.njit(cache=True)
def tree_fps(points: np.ndarray, num_samples: int, start_index: int) -> np.ndarray:
    """``farthest_point_indices`` without its checks, for callers that made them: points (N, 3)
    C-contiguous float32, finite; 1 <= num_samples <= N; 0 <= start_index < N."""
    n = points.shape[0]
    xs, ys, zs, index, begin, end, first_child, low, high = _build_tree(points, _LEAF_SIZE)
    num_nodes = begin.shape[0]
    row_of_point = np.empty(n, np.int64)
    row_of_point[index] = np.arange(n)
    dist = np.full(n, np.inf, np.float32)
    node_max = np.full(num_nodes, np.inf, np.float32)  # the largest distance below each node
    node_argmax = index[begin]  # ... and its point (the lowest index among equals)
    picked = np.empty(num_samples, np.int64)
    stack = np.empty(num_nodes, np.int64)
    walked = np.empty(num_nodes, np.int64)  # the inner nodes a pick walked through, in pre-order
    latest = start_index
    for i in range(num_samples):
        picked[i] = latest
        row = row_of_point[latest]
        px, py, pz = xs[row], ys[row], zs[row]
        qx, qy, qz = np.float64(px), np.float64(py), np.float64(pz)
        # Never pick a point twice, even among duplicates (as farthest_point_sample's -1); the maxima above
        # it stay upper bounds until the walk below, which always reaches its leaf, recomputes them.
        dist[row] = -1.0
        top, num_walked = 0, 0
        stack[0] = 0
        while top >= 0:
            node = stack[top]
            top -= 1
            gx = max(low[node, 0] - qx, 0.0, qx - high[node, 0])
            gy = max(low[node, 1] - qy, 0.0, qy - high[node, 1])
            gz = max(low[node, 2] - qz, 0.0, qz - high[node, 2])
            if (gx * gx + gy * gy + gz * gz) * (1.0 - 1e-6) > node_max[node]:
                continue  # no distance below this node can shrink
            child = first_child[node]
            if child >= 0:
                walked[num_walked] = node
                num_walked += 1
                stack[top + 1] = child + 1
                stack[top + 2] = child
                top += 2
                continue
            b, e = begin[node], end[node]
            for r in range(b, e):
                dx, dy, dz = xs[r] - px, ys[r] - py, zs[r] - pz
                dist[r] = min(dist[r], dx * dx + dy * dy + dz * dz)
            best, best_row = dist[b], b
            for r in range(b + 1, e):
                if dist[r] > best:
                    best, best_row = dist[r], r
            node_max[node], node_argmax[node] = best, index[best_row]
        for k in range(num_walked - 1, -1, -1):  # children before their parents
            node = walked[k]
            a, b = first_child[node], first_child[node] + 1
            if node_max[b] > node_max[a] or (node_max[b] == node_max[a] and node_argmax[b] < node_argmax[a]):
                node_max[node], node_argmax[node] = node_max[b], node_argmax[b]
            else:
                node_max[node], node_argmax[node] = node_max[a], node_argmax[a]
        latest = node_argmax[0]
    return picked
