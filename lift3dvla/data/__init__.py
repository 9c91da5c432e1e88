"""Demonstration data: zarr stores, datasets, PLY export and Lightning DataModules.

Collection (``lift3dvla.data.collect``) drives the simulator and is imported on its own.
"""

from lift3dvla.data.datamodules import ActionChunkDataModule, GeometryDataModule, split_episodes
from lift3dvla.data.datasets import ActionChunkDataset, GeometryPairDataset
from lift3dvla.data.export import export_ply
from lift3dvla.data.store import (
    CorruptStoreError,
    DemoStore,
    IncompatibleStoreError,
    IncompleteStoreError,
    NotAStoreError,
    StoreError,
    StoreLayout,
    store_path,
)

__all__ = [
    "ActionChunkDataModule",
    "ActionChunkDataset",
    "CorruptStoreError",
    "DemoStore",
    "GeometryDataModule",
    "GeometryPairDataset",
    "IncompatibleStoreError",
    "IncompleteStoreError",
    "NotAStoreError",
    "StoreError",
    "StoreLayout",
    "export_ply",
    "split_episodes",
    "store_path",
]
