"""Rebuild a policy from its Lightning checkpoint alone."""

from __future__ import annotations

import importlib
from pathlib import Path

import torch


def _import(path: str):
    module, _, name = path.rpartition(".")
    return getattr(importlib.import_module(module), name)


def load_policy(path: str | Path, map_location: str = "cpu"):
    """A policy LightningModule in eval mode, with its normalisers, from ``path``.

    The stage-1 encoder is rebuilt from the config stored in the checkpoint, so the file it was
    first loaded from need not exist any more.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    checkpoint = torch.load(path, map_location=map_location, weights_only=False)
    if not isinstance(checkpoint, dict) or "policy_class" not in checkpoint:
        raise ValueError(f"{path} is not a lift3dvla policy checkpoint (no 'policy_class'; a GC-MAE checkpoint is an encoder)")
    cls = _import(checkpoint["policy_class"])
    encoder = _import(checkpoint["encoder_class"]).from_config(checkpoint["encoder_config"])
    policy = cls.load_from_checkpoint(path, map_location=map_location, encoder_path=None, encoder=encoder)
    policy.eval()
    return policy
