"""Datasets, splits, normalisation (the policies' Normalizer), DataModules and PLY export on real collected stores."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from lift3dvla.data import (
    ActionChunkDataModule,
    ActionChunkDataset,
    DemoStore,
    GeometryDataModule,
    GeometryPairDataset,
    export_ply,
    split_episodes,
    store_path,
)
from lift3dvla.models import Normalizer

ROOT = Path(__file__).resolve().parents[1]


# -- store reading --------------------------------------------------------------------------------


def test_lazy_reads(small_store):
    everything = small_store.read("point_cloud", slice(None))
    np.testing.assert_array_equal(small_store.read("point_cloud", 5), everything[5])
    np.testing.assert_array_equal(small_store.read("point_cloud", np.array([7, 2, 9])), everything[[7, 2, 9]])
    span = small_store.episode_slice(2)
    assert span.stop == small_store.num_frames and span.start == small_store.episode_ends[1]
    assert small_store.episode_lengths().sum() == small_store.num_frames
    with pytest.raises(IndexError):
        small_store.episode_slice(3)
    with pytest.raises(IndexError):
        small_store.read("state", [small_store.num_frames])
    with pytest.raises(KeyError, match="no data/rgb"):
        small_store.array("rgb")


# -- action chunks --------------------------------------------------------------------------------


@pytest.mark.parametrize("horizon", [1, 4, 7])
def test_action_chunks_padded_and_masked_at_episode_ends(small_store, horizon):
    episodes = [0, 2]
    data = ActionChunkDataset([small_store], [episodes], horizon=horizon)
    actions = small_store.read("action", slice(None))
    states = small_store.read("state", slice(None))
    spans = [small_store.episode_slice(e) for e in episodes]
    assert len(data) == sum(s.stop - s.start for s in spans)
    index = 0
    for span in spans:  # brute force: every frame of every selected episode, in order
        for t in range(span.start, span.stop):
            item = data[index]
            index += 1
            for k in range(horizon):
                valid = t + k < span.stop
                assert bool(item["action_mask"][k]) == valid
                expected = actions[t + k] if valid else actions[span.stop - 1]
                np.testing.assert_array_equal(item["action"][k].numpy(), expected)
            np.testing.assert_array_equal(item["state"].numpy(), states[t])
    last = data[len(data) - 1]
    assert last["action_mask"].tolist() == [True] + [False] * (horizon - 1)
    assert last["instruction"] == "reach the goal position with the gripper" and last["task"] == 0
    assert last["point_cloud"].shape == (64, 3) and last["camera_to_world"].shape == (4, 4)


def test_items_read_only_their_frame(small_store, monkeypatch):
    data = ActionChunkDataset([small_store], [[1]], horizon=4)
    calls = []
    original = DemoStore.read
    monkeypatch.setattr(DemoStore, "read", lambda self, name, frames: calls.append((name, frames)) or original(self, name, frames))
    data[3]
    assert [(name, np.asarray(frames).tolist()) for name, frames in calls] == [("point_cloud", [small_store.episode_slice(1).start + 3])]


def test_chunk_cache_reads_each_chunk_once_and_keeps_to_its_size(small_store, monkeypatch):
    per_chunk = small_store.array("point_cloud").chunks[0]
    chunk_bytes = per_chunk * 64 * 3 * 4
    clouds = small_store.read("point_cloud", slice(None))
    calls = []
    original = DemoStore.read
    monkeypatch.setattr(DemoStore, "read", lambda self, name, frames: calls.append(frames) or original(self, name, frames))
    data = GeometryPairDataset([small_store], [[0, 1, 2]], frame_gap=3, read_cache_mb=100 * chunk_bytes / 2**20)
    for index in range(len(data)):  # every item as the store holds it
        item = data[index]
        t = int(data.frames[index])
        np.testing.assert_array_equal(item["point_cloud"].numpy(), clouds[t])
        np.testing.assert_array_equal(item["next_point_cloud"].numpy(), clouds[t + 3])
    assert len(calls) == len(set(map(str, calls))) == -(-small_store.num_frames // per_chunk)  # each chunk once
    # Room for two chunks: the least recently used one goes, the size stays within the bound.
    small = GeometryPairDataset([small_store], [[0, 1, 2]], frame_gap=1, read_cache_mb=2.5 * chunk_bytes / 2**20)
    calls.clear()
    for t in (0, per_chunk, 2 * per_chunk, 0):
        small[int(np.flatnonzero(small.frames == t)[0])]
    chunks = [(c.start // per_chunk) for c in calls]
    assert chunks == [0, 1, 2, 0] and small.cache.bytes <= 2.5 * chunk_bytes  # chunk 0 read again after two others
    with pytest.raises(ValueError, match="read_cache_mb must be >= 0"):
        GeometryDataModule(str(small_store.path.parent), "reach", read_cache_mb=-1)


def test_rgb_items(rgb_store, small_store):
    data = ActionChunkDataset([rgb_store], [[0, 1]], rgb=True)
    item = data[10]
    assert item["rgb"].shape == (3, 224, 224) and item["rgb"].dtype == torch.float32
    assert 0.0 <= item["rgb"].min() and item["rgb"].max() <= 1.0 and item["rgb"].std() > 0.05
    np.testing.assert_allclose(item["rgb"].permute(1, 2, 0).numpy() * 255, rgb_store.read("rgb", 10), atol=1e-3)
    assert rgb_store.read("point_rgb", 10).shape == (1024, 3)
    with pytest.raises(ValueError, match="no images"):
        ActionChunkDataset([small_store], [[0]], rgb=True)


# -- geometry pairs -------------------------------------------------------------------------------


@pytest.mark.parametrize("gap", [1, 3])
def test_geometry_pairs_stay_inside_episodes(small_store, gap):
    data = GeometryPairDataset([small_store], [[0, 1, 2]], frame_gap=gap)
    lengths = small_store.episode_lengths()
    assert len(data) == sum(max(0, int(n) - gap) for n in lengths)
    clouds = small_store.read("point_cloud", slice(None))
    ends = small_store.episode_ends
    for index in (0, len(data) // 2, len(data) - 1):
        item = data[index]
        t = int(data.frames[index])
        assert np.searchsorted(ends, t, side="right") == np.searchsorted(ends, t + gap, side="right")  # same episode
        np.testing.assert_array_equal(item["point_cloud"].numpy(), clouds[t])
        np.testing.assert_array_equal(item["next_point_cloud"].numpy(), clouds[t + gap])
        assert item["camera_to_world"].shape == (4, 4) and item["task"] == 0


def test_frame_gap_past_the_shortest_episode_is_refused(small_store):
    shortest = int(small_store.episode_lengths().min())
    with pytest.raises(ValueError, match=f"frame_gap={shortest} is past the shortest.*frame_gap must be in \\[1, {shortest - 1}\\]"):
        GeometryPairDataset([small_store], [[0, 1, 2]], frame_gap=shortest)
    assert len(GeometryPairDataset([small_store], [[0, 1, 2]], frame_gap=shortest - 1)) > 0


# -- normalisation --------------------------------------------------------------------------------


def test_normalizer_round_trip_and_range():
    gen = torch.Generator().manual_seed(0)
    data = torch.randn(200, 5, generator=gen) * torch.tensor([1.0, 10.0, 0.01, 3.0, 1.0]) + 4.0
    data[:, 4] = 2.5  # a constant dimension
    normalizer = Normalizer(5).fit(data)
    y = normalizer.normalize(data)
    assert torch.allclose(y[:, :4].min(0).values, torch.full((4,), -1.0), atol=1e-6)
    assert torch.allclose(y[:, :4].max(0).values, torch.full((4,), 1.0), atol=1e-6)
    assert torch.all(y[:, 4] == 0)
    assert torch.allclose(normalizer.unnormalize(y), data, rtol=1e-6, atol=1e-6)
    restored = Normalizer(5)
    restored.load_state_dict(normalizer.state_dict())
    assert torch.equal(restored.normalize(data), y)
    again = Normalizer.from_stats(**normalizer.stats())
    assert torch.allclose(again.unnormalize(again.normalize(data)), data, rtol=1e-6, atol=1e-6)
    with pytest.raises(RuntimeError, match="before fit"):
        Normalizer(3).normalize(torch.zeros(3))
    with pytest.raises(ValueError, match=r"shape \(N >= 1, 5\)"):
        Normalizer(5).fit(torch.zeros(4, 3))


# -- splits and DataModules -------------------------------------------------------------------------


def test_split_by_episode_is_seeded_and_disjoint():
    train, val = split_episodes(40, 0.1, seed=0, task="reach")
    assert len(val) == 4 and sorted(train + val) == list(range(40))
    assert (train, val) == split_episodes(40, 0.1, seed=0, task="reach")
    assert val != split_episodes(40, 0.1, seed=1, task="reach")[1]
    assert split_episodes(2, 0.1, 0, "reach")[1] != [] and split_episodes(1, 0.1, 0, "reach") == ([0], [])
    with pytest.raises(ValueError, match="val_episodes"):
        split_episodes(10, 1.0, 0, "reach")


def test_action_chunk_datamodule(small_store_dir, small_store):
    dm = ActionChunkDataModule(str(small_store_dir), "reach", batch_size=16, val_episodes=0.34, num_points=64, action_dim=4)
    dm.setup("fit")
    train_eps = {int(np.searchsorted(small_store.episode_ends, t, side="right")) for t in dm.train_dataset.frames}
    val_eps = {int(np.searchsorted(small_store.episode_ends, t, side="right")) for t in dm.val_dataset.frames}
    assert train_eps and val_eps and not train_eps & val_eps and train_eps | val_eps == {0, 1, 2}
    # The sizes a policy is built for, and the frames its normalisers are fitted on: the training split's only.
    assert (dm.state_dim, dm.action_dim) == (4, 4)
    states, actions = dm.training_frames()
    np.testing.assert_array_equal(actions.numpy(), small_store.read("action", dm.train_dataset.frames))
    np.testing.assert_array_equal(states.numpy(), small_store.read("state", dm.train_dataset.frames))
    batch = next(iter(dm.train_dataloader()))
    assert batch["point_cloud"].shape == (16, 64, 3) and batch["action"].shape == (16, 4, 4) and len(batch["instruction"]) == 16
    assert dm.instructions == ["reach the goal position with the gripper"]
    # The policy owns the statistics (they travel in its checkpoint): the data module keeps no copy.
    assert dm.state_dict() == {}
    fresh = ActionChunkDataModule(str(small_store_dir), "reach", batch_size=16, val_episodes=0.0, num_points=64)
    assert fresh.action_dim == 4 and fresh.train_dataset is None  # read from the store's layout, before setup
    fresh.setup("fit")
    assert len(fresh.training_frames()[1]) == small_store.num_frames and fresh.val_dataloader() == []


def test_datamodules_check_the_stores(small_store_dir):
    with pytest.raises(ValueError, match="num_points=1024 but .* 64 points"):
        GeometryDataModule(str(small_store_dir), "reach", batch_size=4).setup("fit")
    with pytest.raises(ValueError, match="action_dim=7 but .* 4-D actions"):
        ActionChunkDataModule(str(small_store_dir), ["reach"], batch_size=4, num_points=64, action_dim=7).setup("fit")
    with pytest.raises(ValueError, match="unknown MetaWorld task"):
        GeometryDataModule(str(small_store_dir), "reech", batch_size=4)
    with pytest.raises(Exception, match="not a zarr store"):
        GeometryDataModule(str(small_store_dir), "drawer-open", batch_size=4, num_points=64).setup("fit")


def test_geometry_datamodule_with_workers(small_store_dir, small_store):
    dm = GeometryDataModule(str(small_store_dir), "reach", batch_size=8, num_workers=2, max_episodes=2, val_episodes=0.5, num_points=64)
    dm.setup("fit")
    used = np.concatenate([dm.train_dataset.frames, dm.val_dataset.frames])
    assert used.max() < small_store.episode_ends[1]  # max_episodes=2: episodes 0 and 1 only
    batches = list(dm.train_dataloader())
    assert batches and batches[0]["point_cloud"].shape == (8, 64, 3) and batches[0]["next_point_cloud"].shape == (8, 64, 3)


def test_multi_task_mixing_and_balance(small_store_dir, tmp_path):
    # Two tasks at the same point count: a second small store (button-press, 64 points).
    from lift3dvla.data.collect import CollectConfig, collect

    out = tmp_path / "mix"
    shutil.copytree(store_path(small_store_dir, "reach"), store_path(out, "reach"))
    collect(CollectConfig(tasks=("button-press",), episodes=1, out=str(out), num_points=64, rgb=False))
    dm = ActionChunkDataModule(str(out), "reach,button-press", batch_size=32, val_episodes=0.0, num_points=64, balance_tasks=True)
    dm.setup("fit")
    per_task = dm.train_dataset.frames_per_store()
    assert len(per_task) == 2 and per_task.min() > 0
    tasks = torch.cat([batch["task"] for batch in dm.train_dataloader()])
    share = (tasks == 1).float().mean().item()
    assert abs(share - 0.5) < 0.15  # balanced, whatever the frame counts
    assert dm.instructions[1] == "press the button from the front"


# -- looking at the data ------------------------------------------------------------------------------


def test_export_ply_round_trip(rgb_store, tmp_path):
    cloud, colors = rgb_store.read("point_cloud", 3), rgb_store.read("point_rgb", 3)
    path = export_ply(cloud, tmp_path / "frame.ply", colors=colors)
    loaded = trimesh.load(path)
    np.testing.assert_allclose(loaded.vertices, cloud, atol=1e-6)
    np.testing.assert_array_equal(loaded.colors[:, :3], colors)
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        export_ply(np.zeros((4, 2)), tmp_path / "bad.ply")


@pytest.mark.slow  # a Jupyter kernel
def test_notebook_runs_on_a_store(rgb_store_dir, tmp_path):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    notebook = nbformat.read(ROOT / "notebooks" / "data.ipynb", as_version=4)
    os.environ["LIFT3DVLA_DATA_DIR"] = str(rgb_store_dir)
    try:
        nbclient.NotebookClient(notebook, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}).execute()
    finally:
        del os.environ["LIFT3DVLA_DATA_DIR"]
    outputs = [o for cell in notebook.cells if cell.cell_type == "code" for o in cell.outputs]
    assert any(o.get("output_type") == "display_data" and "image/png" in o.get("data", {}) for o in outputs)
    assert not any(o.get("output_type") == "error" for o in outputs)


def test_scene_augmentation_moves_cloud_state_and_action_together():
    from lift3dvla.data.augment import augment_scene

    torch.manual_seed(0)
    batch = {"point_cloud": torch.rand(4, 50, 3), "state": torch.rand(4, 4), "action": torch.rand(4, 2, 4) - 0.5, "task": torch.arange(4)}
    assert augment_scene(batch, 0.0, 0.0, 0.0) is batch
    out = augment_scene(batch, 0.05, 0.1, 0.0, generator=torch.Generator().manual_seed(1))
    for i in range(4):  # brute force: recover each item's scale and offset from its cloud, check state and action
        p, q = batch["point_cloud"][i], out["point_cloud"][i]
        factor = (q - q.mean(0)).norm() / (p - p.mean(0)).norm()
        offset = q.mean(0) - p.mean(0)
        assert 0.9 - 1e-6 <= factor <= 1.1 + 1e-6 and offset.abs().max() <= 0.05 + 1e-6
        torch.testing.assert_close(q, (p - p.mean(0)) * factor + p.mean(0) + offset)
        torch.testing.assert_close(out["state"][i, :3], (batch["state"][i, :3] - p.mean(0)) * factor + p.mean(0) + offset)
        torch.testing.assert_close(out["state"][i, 3:], batch["state"][i, 3:])  # the gripper is not a position
        torch.testing.assert_close(out["action"][i, :, :3], batch["action"][i, :, :3] * factor)
        torch.testing.assert_close(out["action"][i, :, 3:], batch["action"][i, :, 3:])
    assert not torch.allclose(out["point_cloud"], batch["point_cloud"]) and out["task"] is batch["task"]
    jittered = augment_scene(batch, 0.0, 0.0, 0.01, generator=torch.Generator().manual_seed(2))
    assert 0.008 < (jittered["point_cloud"] - batch["point_cloud"]).std() < 0.012
    torch.testing.assert_close(jittered["state"], batch["state"])


def test_shuffling_permutes_each_cloud_and_changes_the_lifted_groups_not_pointnet():
    from lift3dvla.data.augment import augment_scene
    from lift3dvla.models import LiftedPointEncoder, PointNetEncoder

    torch.manual_seed(0)
    batch = {"point_cloud": torch.rand(3, 64, 3) * 0.4 - 0.2, "state": torch.rand(3, 4), "action": torch.rand(3, 1, 4)}
    out = augment_scene(batch, 0.0, 0.0, 0.0, shuffle=True, generator=torch.Generator().manual_seed(3))
    assert out["state"] is batch["state"] and out["action"] is batch["action"]
    for p, q in zip(batch["point_cloud"], out["point_cloud"]):  # the same points, in another order
        assert not torch.equal(p, q)
        torch.testing.assert_close(p[torch.argsort(p[:, 0])], q[torch.argsort(q[:, 0])], rtol=0, atol=0)
    eye = torch.eye(4).expand(3, 4, 4)
    lifted = LiftedPointEncoder(depth=1, num_groups=8, group_size=8).eval()
    pointnet = PointNetEncoder().eval()
    with torch.no_grad():  # FPS starts at the first point: other centres, other tokens; a max-pool does not care
        assert not torch.allclose(lifted(batch["point_cloud"], eye).pool("mean"), lifted(out["point_cloud"], eye).pool("mean"), atol=1e-4)
        torch.testing.assert_close(pointnet(batch["point_cloud"], eye).pool("encoder"), pointnet(out["point_cloud"], eye).pool("encoder"))


def test_augmentation_applies_to_training_batches_only_and_refuses_bad_values(small_store_dir):
    from types import SimpleNamespace

    with pytest.raises(ValueError, match=r"augment_shift must be in \[0, 0.2\]"):
        ActionChunkDataModule(str(small_store_dir), "reach", augment_shift=-0.1)
    dm = ActionChunkDataModule(str(small_store_dir), "reach", num_points=64, augment_shift=0.05)
    batch = {"point_cloud": torch.rand(2, 64, 3), "state": torch.rand(2, 4), "action": torch.rand(2, 4, 4)}
    dm.trainer = SimpleNamespace(training=False)
    assert dm.on_after_batch_transfer(batch, 0) is batch
    dm.trainer = SimpleNamespace(training=True)
    assert not torch.allclose(dm.on_after_batch_transfer(batch, 0)["point_cloud"], batch["point_cloud"])
