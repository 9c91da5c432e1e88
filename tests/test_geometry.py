"""Geometry core against brute-force references on small inputs."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lift3dvla.geometry import (
    camera_intrinsics,
    chamfer_l2,
    crop_mask,
    depth_to_camera_points,
    depth_to_world_points,
    farthest_point_sample,
    gather_points,
    knn,
    knn_group,
    resample_indices,
    transform_points,
)
from lift3dvla.geometry.cloud_fps import farthest_point_indices as cloud_farthest_point_indices
from lift3dvla.geometry.sampling import farthest_point_sample_loop


def brute_force_fps(points: np.ndarray, m: int, start: int = 0) -> list[int]:
    chosen = [start]
    for _ in range(m - 1):
        best, best_d = -1, -1.0
        for j in range(len(points)):
            d = min(float(np.sum((points[j] - points[c]) ** 2)) for c in chosen)
            if d > best_d:
                best, best_d = j, d
        chosen.append(best)
    return chosen


def coverage_radius(points: np.ndarray, chosen) -> float:
    return float(np.max(np.min(np.linalg.norm(points[:, None] - points[list(chosen)][None], axis=-1), axis=1)))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fps_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    clouds = rng.normal(size=(3, 60, 3))
    index = farthest_point_sample(torch.tensor(clouds), 12, start_index=0)
    assert index.shape == (3, 12)
    for cloud, row in zip(clouds, index.tolist()):
        reference = brute_force_fps(cloud, 12)
        assert len(set(row)) == 12
        assert coverage_radius(cloud, row) == pytest.approx(coverage_radius(cloud, reference))
        assert row == reference


def test_fps_distinct_even_with_duplicate_points():
    cloud = torch.zeros(1, 10, 3)
    cloud[0, :3] = torch.tensor([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]])
    index = farthest_point_sample(cloud, 8)
    assert len(set(index[0].tolist())) == 8


def test_fps_random_start_and_errors():
    cloud = torch.rand(2, 20, 3)
    gen = torch.Generator().manual_seed(0)
    index = farthest_point_sample(cloud, 5, start_index=None, generator=gen)
    assert all(len(set(r)) == 5 for r in index.tolist())
    with pytest.raises(ValueError, match="num_samples"):
        farthest_point_sample(cloud, 21)
    with pytest.raises(ValueError, match=r"\(B, N, 3\)"):
        farthest_point_sample(torch.rand(20, 3), 5)
    with pytest.raises(ValueError, match="floating-point"):
        farthest_point_sample(torch.ones(1, 20, 3, dtype=torch.long), 5)
    bad = cloud.clone()
    bad[0, 3, 1] = float("nan")
    with pytest.raises(ValueError, match="NaN or inf"):
        farthest_point_sample(bad, 5)


def fps_test_clouds() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    blobs = [rng.normal(centre, scale, (n, 3)) for centre, scale, n in (((0, 0, 0), 0.01, 1500), ((1, 0, 0), 0.2, 500), ((0, 2, 1), 0.05, 40))]
    lattice = np.stack(np.meshgrid(*[np.arange(12)] * 3, indexing="ij"), -1).reshape(-1, 3)  # equal distances everywhere
    return {
        "uniform": rng.uniform(-1, 1, (3000, 3)),
        "blobs of very different density": np.concatenate(blobs),
        "lattice (exact ties)": lattice * 0.01,
        "repeated points": np.repeat(rng.uniform(size=(400, 3)), 3, axis=0),
        "one point many times": np.zeros((300, 3)),
        "a flat sheet": np.c_[rng.uniform(size=(2000, 2)), np.zeros(2000)],
        # Midpoint splits peel the tail off one point at a time: a deep, lopsided tree.
        "a far-flung tail": np.concatenate([rng.uniform(size=(1500, 3)), np.c_[2.0 ** np.arange(1, 40), np.zeros((39, 2))]]),
    }


@pytest.mark.parametrize("name", list(fps_test_clouds()))
def test_cloud_fps_picks_the_sequence_of_farthest_point_sample(name):
    cloud = fps_test_clouds()[name].astype(np.float32)
    for num_samples, start in ((len(cloud) // 3, 0), (len(cloud), 7)):
        reference = farthest_point_sample_loop(torch.from_numpy(cloud)[None], num_samples, torch.tensor([start]))[0].numpy()
        np.testing.assert_array_equal(cloud_farthest_point_indices(cloud, num_samples, start), reference)


def test_cpu_fps_is_the_batched_loop_also_from_random_starts():
    clouds = torch.from_numpy(np.stack([fps_test_clouds()[name][:1000] for name in ("uniform", "blobs of very different density")]).astype(np.float32))
    starts = torch.randint(0, 1000, (2,), generator=torch.Generator().manual_seed(5))
    index = farthest_point_sample(clouds, 64, start_index=None, generator=torch.Generator().manual_seed(5))
    torch.testing.assert_close(index, farthest_point_sample_loop(clouds, 64, starts))


def test_cloud_fps_matches_brute_force_and_refuses_bad_input():
    cloud = np.random.default_rng(4).normal(size=(80, 3))
    assert cloud_farthest_point_indices(cloud, 15).tolist() == brute_force_fps(cloud.astype(np.float32), 15)
    with pytest.raises(ValueError, match="num_samples"):
        cloud_farthest_point_indices(cloud, 81)
    with pytest.raises(ValueError, match="start_index"):
        cloud_farthest_point_indices(cloud, 5, start_index=80)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        cloud_farthest_point_indices(cloud[:, :2], 5)
    cloud[3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN or inf"):
        cloud_farthest_point_indices(cloud, 5)


def test_knn_matches_brute_force():
    rng = np.random.default_rng(3)
    points, query = rng.normal(size=(2, 50, 3)), rng.normal(size=(2, 7, 3))
    index = knn(torch.tensor(query), torch.tensor(points), 5).numpy()
    for b in range(2):
        dist = np.linalg.norm(query[b][:, None] - points[b][None], axis=-1)
        np.testing.assert_array_equal(index[b], np.argsort(dist, axis=1)[:, :5])
    with pytest.raises(ValueError, match="k must be"):
        knn(torch.tensor(query), torch.tensor(points), 51)


def test_knn_group_is_relative_to_centres():
    points = torch.rand(2, 40, 3)
    centers = points[:, :4]
    groups, index = knn_group(points, centers, 6)
    assert groups.shape == (2, 4, 6, 3)
    torch.testing.assert_close(groups + centers.unsqueeze(2), gather_points(points, index))
    # A centre taken from the cloud is its own nearest neighbour.
    torch.testing.assert_close(groups[:, :, 0], torch.zeros(2, 4, 3))


def test_chamfer_hand_example_and_identity():
    pred = torch.tensor([[[0.0, 0, 0], [1.0, 0, 0]]])
    target = torch.tensor([[[0.0, 0, 0], [0.0, 2.0, 0]]])
    # pred->target: min squared distances 0 and 1 -> 0.5; target->pred: 0 and 4 -> 2.0
    assert chamfer_l2(pred, target).item() == pytest.approx(2.5)
    same = torch.rand(5, 8, 3)
    torch.testing.assert_close(chamfer_l2(same, same.flip(1), reduction="none"), torch.zeros(5), atol=1e-6, rtol=0)


def test_chamfer_matches_brute_force_per_group():
    rng = np.random.default_rng(4)
    pred, target = rng.normal(size=(4, 9, 3)), rng.normal(size=(4, 11, 3))
    got = chamfer_l2(torch.tensor(pred), torch.tensor(target), reduction="none").numpy()
    for m in range(4):
        sq = np.sum((pred[m][:, None] - target[m][None]) ** 2, -1)
        assert got[m] == pytest.approx(sq.min(1).mean() + sq.min(0).mean(), rel=1e-6)
    # Per-group matching differs from one Chamfer over the concatenated groups.
    whole = chamfer_l2(torch.tensor(pred).reshape(1, -1, 3), torch.tensor(target).reshape(1, -1, 3))
    assert whole.item() < got.mean()


def test_intrinsics_and_backprojection_roundtrip():
    k = camera_intrinsics(45.0, 240, 320)
    assert k[0, 0].item() == pytest.approx(120 / math.tan(math.radians(22.5)))
    assert (k[0, 2].item(), k[1, 2].item()) == (160, 120)
    depth = torch.rand(1, 240, 320, dtype=torch.float64) + 0.5
    points = depth_to_camera_points(depth, k)[0]  # (H*W, 3), camera looks along -z
    assert torch.all(points[:, 2] < 0)
    u = k[0, 0] * points[:, 0] / -points[:, 2] + k[0, 2]
    v = -k[1, 1] * points[:, 1] / -points[:, 2] + k[1, 2]
    rows, cols = torch.meshgrid(torch.arange(240.0), torch.arange(320.0), indexing="ij")
    torch.testing.assert_close(u, cols.flatten().double() + 0.5)
    torch.testing.assert_close(v, rows.flatten().double() + 0.5)
    # Top image rows are above the optical axis (camera +y).
    assert points[0, 1] > 0 and points[-1, 1] < 0


def test_world_transform():
    angle = 0.3
    pose = torch.eye(4, dtype=torch.float64)
    pose[:3, :3] = torch.tensor([[math.cos(angle), -math.sin(angle), 0], [math.sin(angle), math.cos(angle), 0], [0, 0, 1]])
    pose[:3, 3] = torch.tensor([1.0, 2.0, 3.0])
    depth = torch.full((1, 4, 4), 2.0, dtype=torch.float64)
    k = camera_intrinsics(60.0, 4, 4)
    world = depth_to_world_points(depth, k, pose)
    cam = depth_to_camera_points(depth, k)
    torch.testing.assert_close(world[0], cam[0] @ pose[:3, :3].T + pose[:3, 3])
    torch.testing.assert_close(transform_points(world, torch.linalg.inv(pose)), cam)


def test_crop_mask_matches_brute_force():
    points = torch.rand(100, 3) * 2 - 1
    mask = crop_mask(points, (-0.5, -0.2, 0.0), (0.5, 0.7, 1.0))
    expected = [(-0.5 <= x <= 0.5) and (-0.2 <= y <= 0.7) and (0 <= z <= 1) for x, y, z in points.tolist()]
    assert mask.tolist() == expected
    with pytest.raises(ValueError, match="crop box"):
        crop_mask(points, (0, 0, 0), (1, -1, 1))


def test_resample_indices():
    cloud = torch.rand(10, 3)
    down = resample_indices(cloud, 4)
    assert len(set(down.tolist())) == 4
    up = resample_indices(cloud, 25)
    assert up.shape == (25,) and set(up.tolist()) == set(range(10))
    with pytest.raises(ValueError, match="empty"):
        resample_indices(torch.zeros(0, 3), 4)
