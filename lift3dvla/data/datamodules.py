"""LightningDataModules over one or several task stores (multi-task mixing), split by episode.

``GeometryDataModule`` feeds GC-MAE pretraining with frame pairs, ``ActionChunkDataModule`` the
policies with observation / action-chunk items, the sizes a policy is built for, and the training
frames its normalisers are fitted on (the policy owns them). Constructor arguments are type-hinted
for LightningCLI.
"""

from __future__ import annotations

import zlib
from functools import partial
from typing import Any, Callable

import numpy as np
import torch
from lightning.pytorch import LightningDataModule
from torch.utils.data import DataLoader, Dataset, WeightedRandomSampler, default_collate

from lift3dvla.data.augment import augment_scene, check_augmentation
from lift3dvla.data.datasets import ActionChunkDataset, GeometryPairDataset
from lift3dvla.data.store import DemoStore, store_path
from lift3dvla.envs.tasks import INSTRUCTIONS, resolve_tasks


def split_episodes(num_episodes: int, val_fraction: float, seed: int, task: str) -> tuple[list[int], list[int]]:
    """Seeded split of episode indices into (train, val). With val_fraction > 0 and at least two
    episodes, validation gets at least one and training keeps at least one. The task name enters the
    seed so each task's split stays the same whichever other tasks are loaded."""
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_episodes must be a fraction in [0, 1), got {val_fraction}")
    order = np.random.default_rng([seed, zlib.crc32(task.encode())]).permutation(num_episodes)
    n_val = round(num_episodes * val_fraction)
    if val_fraction > 0 and num_episodes >= 2:
        n_val = min(max(n_val, 1), num_episodes - 1)
    return sorted(order[n_val:].tolist()), sorted(order[:n_val].tolist())


def resolve_store_tasks(spec: str | list[str], data_dir: str) -> list[str]:
    """Task names as ``resolve_tasks`` reads them (``paper13``, ``all``, MetaWorld names with ``-v3``
    optional), and besides them the name of any store in ``data_dir`` (``lift3dvla import --task NAME``:
    a user's own task). In order, without duplicates; an unknown name that is no store raises
    ``resolve_tasks``'s error, which lists the valid ones."""
    tasks: list[str] = []
    for item in spec.split(",") if isinstance(spec, str) else list(spec):
        name = item.strip()
        if not name:
            continue
        metaworld = name in ("paper13", "all") or name.removesuffix("-v3") in INSTRUCTIONS
        own = not metaworld and store_path(data_dir, name).exists()
        for task in [name] if own else resolve_tasks([name]):
            if task not in tasks:
                tasks.append(task)
    return tasks or resolve_tasks(spec)  # nothing named: resolve_tasks says so


def env_settings(store_attrs: dict) -> dict:
    """The env settings a store was collected with (camera, image size, point count, crop box)."""
    return {
        "camera": store_attrs["camera"]["name"],
        "image_size": int(store_attrs["camera"]["image_size"]),
        "num_points": int(store_attrs["num_points"]),
        "crop_min": tuple(store_attrs["crop_box"]["min"]),
        "crop_max": tuple(store_attrs["crop_box"]["max"]),
    }


class _DemoDataModule(LightningDataModule):
    """Opening, checking and splitting the stores; the loaders. Subclasses build the datasets.

    ``read_cache_mb``: decoded store chunks each dataset keeps per loader process
    (``lift3dvla.data.datasets.ChunkCache``; 0: none), so a chunk shared by neighbouring frames is read
    once instead of once per item."""

    def __init__(
        self,
        data_dir: str,
        tasks: list[str] | str,
        batch_size: int,
        num_workers: int = 0,
        val_episodes: float = 0.1,
        seed: int = 0,
        max_episodes: int | None = None,
        num_points: int = 1024,
        action_dim: int | None = None,
        read_cache_mb: float = 512,
    ) -> None:
        super().__init__()
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if read_cache_mb < 0:
            raise ValueError(f"read_cache_mb must be >= 0 (0: no cache), got {read_cache_mb}")
        if max_episodes is not None and max_episodes < 1:
            raise ValueError(f"max_episodes must be >= 1 or None, got {max_episodes}")
        self.data_dir, self.tasks = data_dir, resolve_store_tasks(tasks, data_dir)
        self.batch_size, self.num_workers, self.seed = batch_size, num_workers, seed
        self.val_episodes, self.max_episodes = val_episodes, max_episodes
        self.num_points, self.expected_action_dim = num_points, action_dim
        self.read_cache_mb = read_cache_mb
        split_episodes(2, val_episodes, seed, "check")  # reject a bad fraction now, not at setup
        self.stores: list[DemoStore] = []
        self.train_dataset: Dataset | None = None
        self.val_dataset: Dataset | None = None

    def _open_stores(self) -> tuple[list[list[int]], list[list[int]]]:
        """Open every task's store, check it against the config, split its episodes."""
        self.stores = [DemoStore.open(store_path(self.data_dir, task)) for task in self.tasks]
        train, val = [], []
        for task, store in zip(self.tasks, self.stores):
            layout = store.layout
            if layout.num_points != self.num_points:
                raise ValueError(f"num_points={self.num_points} but {store.path} holds clouds of {layout.num_points} points")
            if self.expected_action_dim is not None and layout.action_dim != self.expected_action_dim:
                raise ValueError(f"action_dim={self.expected_action_dim} but {store.path} holds {layout.action_dim}-D actions")
            count = min(store.num_episodes, self.max_episodes or store.num_episodes)
            t, v = split_episodes(count, self.val_episodes, self.seed, task)
            train.append(t)
            val.append(v)
        return train, val

    def _loader(self, dataset: Dataset, train: bool) -> DataLoader:
        generator = torch.Generator().manual_seed(self.seed)
        sampler = self._train_sampler(dataset, generator) if train else None
        return DataLoader(
            dataset,
            batch_size=self.batch_size,
            collate_fn=self._collate(),
            shuffle=train and sampler is None,
            sampler=sampler,
            generator=generator,
            num_workers=self.num_workers,
            persistent_workers=self.num_workers > 0,
            drop_last=train and len(dataset) >= self.batch_size,
        )

    def _train_sampler(self, dataset: Dataset, generator: torch.Generator) -> WeightedRandomSampler | None:
        return None

    def _collate(self) -> Callable[[list], Any] | None:
        return None  # the DataLoader's default_collate

    def train_dataloader(self) -> DataLoader:
        return self._loader(self.train_dataset, train=True)

    def val_dataloader(self) -> DataLoader | list:
        # No validation episodes (val_episodes=0, or one-episode stores): Lightning skips validation.
        return self._loader(self.val_dataset, train=False) if len(self.val_dataset) else []


class GeometryDataModule(_DemoDataModule):
    """(P_t, P_{t+frame_gap}) pairs for GC-MAE (METHOD.md "GC-MAE (stage 1)").

    ``frame_gap`` 8: MetaWorld steps at 80 Hz, so 8 steps is 10 Hz, a frame of the 3-15 Hz robot
    datasets the paper's "next frame" comes from. At 1 the next frame is almost the current one
    (copying it scores Chamfer 0.0006 on the paper's 13 tasks); at 8 copying scores 0.0031
    (docs/results.md, "Representation")."""

    def __init__(
        self,
        data_dir: str,
        tasks: list[str] | str,
        batch_size: int = 32,
        num_workers: int = 0,
        val_episodes: float = 0.1,
        seed: int = 0,
        max_episodes: int | None = None,
        frame_gap: int = 8,
        num_points: int = 1024,
        read_cache_mb: float = 512,
    ) -> None:
        super().__init__(data_dir, tasks, batch_size, num_workers, val_episodes, seed, max_episodes, num_points,
                         read_cache_mb=read_cache_mb)
        self.frame_gap = frame_gap
        # Set by the model before the loaders are built (GC-MAE: its FrameGrouping): a callable
        # (point_cloud, next_point_cloud) -> grouped frames, run on each collated batch in the
        # DataLoader workers, its result under "frames"; None: the batch holds the clouds only.
        self.grouping: Callable[[torch.Tensor, torch.Tensor], Any] | None = None

    def setup(self, stage: str | None = None) -> None:
        if self.train_dataset is not None:
            return
        train, val = self._open_stores()
        self.train_dataset = GeometryPairDataset(self.stores, train, self.frame_gap, self.read_cache_mb)
        self.val_dataset = GeometryPairDataset(self.stores, val, self.frame_gap, self.read_cache_mb) if any(val) else []

    def _collate(self) -> Callable[[list], Any] | None:
        return None if self.grouping is None else partial(_collate_and_group, self.grouping)


def _collate_and_group(grouping: Callable[[torch.Tensor, torch.Tensor], Any], items: list[dict]) -> dict:
    """default_collate, then ``grouping`` of the batch's clouds under "frames" (in the worker)."""
    batch = default_collate(items)
    batch["frames"] = grouping(batch["point_cloud"], batch["next_point_cloud"])
    return batch


class ActionChunkDataModule(_DemoDataModule):
    """Observation / action-chunk items for the policies, mixed over tasks.

    ``state_dim`` / ``action_dim`` are the stores' sizes, read before setup so that ``lift3dvla fit``
    builds the policy for them (``lift3dvla.parsing.lightning``); ``training_frames()`` gives the
    training split's states and actions, which the policy fits its normalisers on once (it owns and
    checkpoints them); ``observation_settings()`` the settings the stores were collected with;
    ``instructions[i]`` is task i's instruction. ``balance_tasks`` draws training items so that every
    task is equally likely. ``augment_shift`` (metres), ``augment_scale`` (relative) and
    ``augment_jitter`` (metres) move the scene of each training batch (``lift3dvla.data.augment``; 0:
    off, the default), ``augment_shuffle`` puts each training cloud's points in a random order (the
    lifted encoder's FPS then picks other groups each epoch); validation sees the demonstrations as
    recorded.
    """

    def __init__(
        self,
        data_dir: str,
        tasks: list[str] | str,
        batch_size: int = 32,
        num_workers: int = 0,
        val_episodes: float = 0.1,
        seed: int = 0,
        max_episodes: int | None = None,
        horizon: int = 4,
        rgb: bool = False,
        num_points: int = 1024,
        action_dim: int | None = None,
        balance_tasks: bool = False,
        augment_shift: float = 0.0,
        augment_scale: float = 0.0,
        augment_jitter: float = 0.0,
        augment_shuffle: bool = False,
        read_cache_mb: float = 512,
    ) -> None:
        super().__init__(data_dir, tasks, batch_size, num_workers, val_episodes, seed, max_episodes, num_points, action_dim,
                         read_cache_mb)
        check_augmentation(augment_shift, augment_scale, augment_jitter)
        self.horizon, self.rgb, self.balance_tasks = horizon, rgb, balance_tasks
        self.augmentation = {"shift": augment_shift, "scale": augment_scale, "jitter": augment_jitter, "shuffle": augment_shuffle}
        self.instructions: list[str] = []
        self._sizes: tuple[int, int] | None = None

    @property
    def state_dim(self) -> int:
        """S: the stores' state size (from their layouts; setup is not needed)."""
        return self._store_sizes()[0]

    @property
    def action_dim(self) -> int:
        """A: the stores' action size (from their layouts; setup is not needed)."""
        return self._store_sizes()[1]

    def _store_sizes(self) -> tuple[int, int]:
        if self._sizes is None:
            stores = self.stores or [DemoStore.open(store_path(self.data_dir, task)) for task in self.tasks]
            sizes = {task: (store.layout.state_dim, store.layout.action_dim) for task, store in zip(self.tasks, stores)}
            if len(set(sizes.values())) > 1:
                raise ValueError(f"the task stores hold different (state_dim, action_dim): {sizes}; one policy trains on stores alike")
            self._sizes = next(iter(sizes.values()))
        return self._sizes

    def setup(self, stage: str | None = None) -> None:
        if self.train_dataset is not None:
            return
        train, val = self._open_stores()
        self.train_dataset = ActionChunkDataset(self.stores, train, self.horizon, self.rgb, self.read_cache_mb)
        self.val_dataset = ActionChunkDataset(self.stores, val, self.horizon, self.rgb, self.read_cache_mb) if any(val) else []
        self.instructions = self.train_dataset.instructions

    def training_frames(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The states (N, S) and actions (N, A) of the training split's frames (after ``setup``): what a
        policy fits its normalisers on (``lift3dvla.policies.Policy.adopt_data``)."""
        data = self.train_dataset
        frames = [data.frames[data.store_index == s] for s in range(len(self.stores))]
        states = torch.cat([values[f] for values, f in zip(data.states, frames)])
        actions = torch.cat([values[f] for values, f in zip(data.actions, frames)])
        return states, actions

    def observation_settings(self) -> dict:
        """The env settings the stores were collected with (after ``setup``; ``env_settings``), which
        rollouts reproduce: one policy trains on stores collected alike."""
        settings = [env_settings(store.attrs) for store in self.stores]
        if any(s != settings[0] for s in settings):
            raise ValueError(
                "the task stores were collected with different observation settings (camera, image size, points, "
                f"crop box): {dict(zip(self.tasks, settings))}; collect them alike to train one policy"
            )
        return settings[0]

    def on_after_batch_transfer(self, batch: dict, dataloader_idx: int) -> dict:
        """Training batches only: the scene augmentation (``lift3dvla.data.augment``), on the device."""
        trainer = getattr(self, "trainer", None)
        if trainer is not None and trainer.training:
            return augment_scene(batch, **self.augmentation)
        return batch

    def _train_sampler(self, dataset: Dataset, generator: torch.Generator) -> WeightedRandomSampler | None:
        if not self.balance_tasks:
            return None
        per_store = dataset.frames_per_store()
        weights = torch.from_numpy(1.0 / per_store[dataset.store_index])
        return WeightedRandomSampler(weights, num_samples=len(dataset), replacement=True, generator=generator)
