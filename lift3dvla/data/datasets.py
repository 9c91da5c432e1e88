"""Torch datasets over demonstration stores; each reads only the frames an item needs, or with
``read_cache_mb`` the chunks that hold them, kept for the next items (``ChunkCache``).

Both take ``stores`` (one per task) and ``episodes`` (per store, the episode indices to use: the
train or validation split), so frames of one episode never fall in two splits. States and actions
are returned raw: the policy owns the normalisers (``lift3dvla.models.normalize``).
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np
import torch
from torch.utils.data import Dataset

from lift3dvla.data.store import DemoStore


class ChunkCache:
    """Decoded chunks of the stores' data arrays, the least recently used dropped past ``max_bytes``.

    A zarr read costs ~1 ms of Python whatever it decodes, and a store's chunk holds several frames
    (clouds: 8), so items of neighbouring frames share chunks: through the cache each chunk is read
    once while it stays (the paper's 13 tasks at 20 demonstrations: ~370 MB of clouds in all), where
    every item read its frames anew before. ``max_bytes`` 0: off, every read goes to the store. Each
    DataLoader worker holds its own copy (the dataset is pickled into it).
    """

    def __init__(self, max_bytes: int) -> None:
        if max_bytes < 0:
            raise ValueError(f"read cache size must be >= 0, got {max_bytes}")
        self.max_bytes, self.bytes = max_bytes, 0
        self._chunks: OrderedDict[tuple[int, str, int], np.ndarray] = OrderedDict()

    def read(self, stores: list[DemoStore], store_index: int, name: str, frames: np.ndarray) -> np.ndarray:
        """``stores[store_index].read(name, frames)`` for an index array ``frames`` (F,) -> (F, ...)."""
        store = stores[store_index]
        if not self.max_bytes:
            return store.read(name, frames)
        per_chunk = store.array(name).chunks[0]
        chunk_of = frames // per_chunk
        parts = {int(c): self._chunk(store, store_index, name, int(c), per_chunk) for c in np.unique(chunk_of)}
        first = next(iter(parts.values()))
        out = np.empty((len(frames), *first.shape[1:]), dtype=first.dtype)
        for row, (chunk, frame) in enumerate(zip(chunk_of.tolist(), frames.tolist())):
            out[row] = parts[chunk][frame - chunk * per_chunk]
        return out

    def _chunk(self, store: DemoStore, store_index: int, name: str, chunk: int, per_chunk: int) -> np.ndarray:
        key = (store_index, name, chunk)
        found = self._chunks.get(key)
        if found is not None:
            self._chunks.move_to_end(key)
            return found
        found = store.read(name, slice(chunk * per_chunk, (chunk + 1) * per_chunk))
        if found.nbytes <= self.max_bytes:
            self._chunks[key] = found
            self.bytes += found.nbytes
            while self.bytes > self.max_bytes:
                _, dropped = self._chunks.popitem(last=False)
                self.bytes -= dropped.nbytes
        return found


def _episode_frames(store: DemoStore, episodes, last_offset: int) -> tuple[np.ndarray, np.ndarray]:
    """Frames t of the given episodes with t + last_offset still in the episode, and each one's
    episode end. -> (frames (F,), ends (F,)) int64."""
    frames, ends = [], []
    for episode in episodes:
        span = store.episode_slice(int(episode))
        t = np.arange(span.start, span.stop - last_offset, dtype=np.int64)
        frames.append(t)
        ends.append(np.full_like(t, span.stop))
    empty = np.zeros(0, dtype=np.int64)
    return (np.concatenate(frames), np.concatenate(ends)) if frames else (empty, empty)


class _MultiStoreDataset(Dataset):
    """Flat index over (store, frame) pairs of several stores."""

    def __init__(self, stores: list[DemoStore], episodes: list, last_offset: int = 0, read_cache_mb: float = 0) -> None:
        if len(stores) != len(episodes):
            raise ValueError(f"need one episode list per store, got {len(stores)} stores and {len(episodes)} lists")
        self.stores = stores
        parts = [_episode_frames(store, eps, last_offset) for store, eps in zip(stores, episodes)]
        self.store_index = np.concatenate([np.full(len(f), i, dtype=np.int64) for i, (f, _) in enumerate(parts)])
        self.frames = np.concatenate([f for f, _ in parts])
        self.episode_ends = np.concatenate([e for _, e in parts])
        self._poses = [torch.tensor(store.attrs["camera"]["camera_to_world"], dtype=torch.float32) for store in stores]
        self.cache = ChunkCache(int(read_cache_mb * 2**20))

    def _read(self, store_index: int, name: str, frames: list[int]) -> np.ndarray:
        """Frames of one store's ``data/<name>`` (through the chunk cache) -> (len(frames), ...)."""
        return self.cache.read(self.stores, store_index, name, np.asarray(frames, dtype=np.int64))

    def __len__(self) -> int:
        return len(self.frames)

    def frames_per_store(self) -> np.ndarray:
        """(num_stores,) items drawn from each store."""
        return np.bincount(self.store_index, minlength=len(self.stores))

    def _locate(self, index: int) -> tuple[DemoStore, int, int, int]:
        s = int(self.store_index[index])
        return self.stores[s], s, int(self.frames[index]), int(self.episode_ends[index])


class GeometryPairDataset(_MultiStoreDataset):
    """(P_t, P_{t+d}) pairs within an episode, for GC-MAE's static and dynamic branches.

    Item: point_cloud (N, 3), next_point_cloud (N, 3) float32 world frame, camera_to_world (4, 4), task (int,
    the store's position in ``stores``).
    """

    def __init__(self, stores: list[DemoStore], episodes: list, frame_gap: int = 8, read_cache_mb: float = 0) -> None:
        if frame_gap < 1:
            raise ValueError(f"frame_gap must be >= 1, got {frame_gap}")
        # Every selected episode must give pairs: a gap past the shortest would silently drop it.
        lengths = [(int(s.episode_lengths()[e]), s.task, int(e)) for s, eps in zip(stores, episodes) for e in eps]
        shortest = min(lengths, default=None)
        if shortest is not None and frame_gap >= shortest[0]:
            raise ValueError(
                f"frame_gap={frame_gap} is past the shortest selected episode ({shortest[1]} episode {shortest[2]}, "
                f"{shortest[0]} frames): frame_gap must be in [1, {shortest[0] - 1}]"
            )
        super().__init__(stores, episodes, last_offset=frame_gap, read_cache_mb=read_cache_mb)
        self.frame_gap = frame_gap

    def __getitem__(self, index: int) -> dict[str, torch.Tensor | int]:
        _, s, t, _ = self._locate(index)
        pair = self._read(s, "point_cloud", [t, t + self.frame_gap])  # 2 N 3
        return {
            "point_cloud": torch.from_numpy(pair[0]),
            "next_point_cloud": torch.from_numpy(pair[1]),
            "camera_to_world": self._poses[s],
            "task": s,
        }


class ActionChunkDataset(_MultiStoreDataset):
    """Observation at frame t with the action chunk a_t .. a_{t+H-1} (METHOD.md "Observation, action").

    Item: point_cloud (N, 3), state (S,), action (H, A), action_mask (H,) bool (False past the episode
    end, where the last action is repeated), instruction (str), task (int), camera_to_world (4, 4),
    and rgb (3, H_img, W_img) float in [0, 1] when ``rgb``.
    """

    def __init__(self, stores: list[DemoStore], episodes: list, horizon: int = 4, rgb: bool = False, read_cache_mb: float = 0) -> None:
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        without = [str(store.path) for store in stores if rgb and "rgb" not in store.array_names]
        if without:
            raise ValueError(f"rgb=True but these stores hold no images (collected with --no-rgb): {', '.join(without)}")
        super().__init__(stores, episodes, read_cache_mb=read_cache_mb)
        self.horizon, self.rgb = horizon, rgb
        # States and actions are a few floats a frame: read each store's once, clouds and images lazily.
        self.states = [torch.from_numpy(store.read("state", slice(None))) for store in stores]
        self.actions = [torch.from_numpy(store.read("action", slice(None))) for store in stores]
        self.instructions = [store.attrs["instruction"] for store in stores]

    def __getitem__(self, index: int) -> dict:
        _, s, t, end = self._locate(index)
        steps = torch.arange(t, t + self.horizon)
        mask = steps < end
        item = {
            "point_cloud": torch.from_numpy(self._read(s, "point_cloud", [t])[0]),
            "state": self.states[s][t],
            "action": self.actions[s][steps.clamp_max(end - 1)],  # H A, the last action repeated
            "action_mask": mask,
            "instruction": self.instructions[s],
            "task": s,
            "camera_to_world": self._poses[s],
        }
        if self.rgb:
            item["rgb"] = torch.from_numpy(self._read(s, "rgb", [t])[0]).permute(2, 0, 1).float().div_(255.0)
        return item
