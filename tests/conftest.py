"""Shared fixtures: small real demonstration stores, collected once per test session."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

import lift3dvla.envs  # noqa: F401  (rendering set-up before anything imports MuJoCo)
from lift3dvla.data.collect import CollectConfig, collect
from lift3dvla.data.repair import repairing_path, replaced_path
from lift3dvla.data.store import DemoStore, store_path

# A fast store: 3 reach episodes of 64-point clouds, no images.
SMALL = {"tasks": ("reach",), "episodes": 3, "num_points": 64, "rgb": False}


def small_config(out, **overrides) -> CollectConfig:
    """The config of the ``small_store`` fixture, written to ``out`` (tests rerun and extend it)."""
    return CollectConfig(out=str(out), **{**SMALL, **overrides})


def halfway_swapped(path: Path) -> tuple[Path, Path]:
    """The store at ``path`` as a repair leaves it between the two renames of its swap: set aside, its
    whole copy not yet moved in. Returns (the set-aside store, the copy)."""
    replaced, copy = replaced_path(path), repairing_path(path)
    os.replace(path, replaced)
    shutil.copytree(replaced, copy)
    return replaced, copy


@pytest.fixture(scope="session")
def small_store_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("small")
    collect(small_config(out))
    return out


@pytest.fixture(scope="session")
def small_store(small_store_dir) -> DemoStore:
    return DemoStore.open(store_path(small_store_dir, "reach"))


@pytest.fixture(scope="session")
def rgb_store_dir(tmp_path_factory):
    """2 button-press episodes at the real sizes: 1024 points, 224x224 RGB, per-point colours."""
    out = tmp_path_factory.mktemp("rgb")
    collect(CollectConfig(tasks=("button-press",), episodes=2, out=str(out), rgb=True, point_colors=True))
    return out


@pytest.fixture(scope="session")
def rgb_store(rgb_store_dir) -> DemoStore:
    return DemoStore.open(store_path(rgb_store_dir, "button-press"))


@pytest.fixture(scope="session")
def reach_policy(small_store_dir, tmp_path_factory):
    """A policy checkpoint trained (one step) on reach only."""
    from lightning.pytorch import Trainer

    from lift3dvla.data import ActionChunkDataModule
    from lift3dvla.models import PointNetEncoder
    from lift3dvla.training import SingleTaskPolicy

    out = tmp_path_factory.mktemp("reach-policy")
    policy = SingleTaskPolicy(state_dim=4, action_dim=4, encoder=PointNetEncoder(embed_dim=32, hidden_dims=(16, 32)), hidden_dim=32)
    trainer = Trainer(accelerator="cpu", max_steps=1, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                      enable_model_summary=False, default_root_dir=out)
    trainer.fit(policy, datamodule=ActionChunkDataModule(str(small_store_dir), "reach", batch_size=8, num_points=64, val_episodes=0.0))
    trainer.save_checkpoint(out / "policy.ckpt")
    return out / "policy.ckpt"
