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


def load_encoder(path: str | Path) -> torch.nn.Module:
    """The point encoder inside any of our files, frozen-ready (eval mode), without executing code:
    an encoder export (``encoder.pt``), a GC-MAE checkpoint, or a policy checkpoint (its lifted or
    PointNet encoder). Only tensors and plain containers are read (``weights_only=True``)."""
    from lift3dvla.models import LiftedPointEncoder, PointNetEncoder
    from lift3dvla.models.encoder import EXPORT_FORMAT

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"encoder file {path} does not exist")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # pickled objects beyond tensors and containers: refused, never run
        raise ValueError(
            f"{path} cannot be read as plain tensors ({type(error).__name__}); give the encoder.pt export "
            "written next to the checkpoints, or a policy checkpoint"
        ) from error
    if isinstance(blob, dict) and "encoder_export" in blob:
        blob = blob["encoder_export"]
    if isinstance(blob, dict) and blob.get("format") == EXPORT_FORMAT:
        encoder = LiftedPointEncoder.from_config(blob["config"])
        state = blob["state_dict"]
    elif isinstance(blob, dict) and "encoder_class" in blob and "state_dict" in blob:
        classes = {f"{c.__module__}.{c.__qualname__}": c for c in (LiftedPointEncoder, PointNetEncoder)}
        if blob["encoder_class"] not in classes:
            raise ValueError(f"{path}: encoder class {blob['encoder_class']!r} is not one of {', '.join(classes)}")
        encoder = classes[blob["encoder_class"]].from_config(blob["encoder_config"])
        state = {k.removeprefix("encoder."): v for k, v in blob["state_dict"].items() if k.startswith("encoder.")}
    else:
        raise ValueError(f"{path} is not a lift3dvla encoder export, GC-MAE checkpoint or policy checkpoint")
    try:
        encoder.load_state_dict(state)
    except RuntimeError as error:
        raise ValueError(f"{path}: weights do not match their own config: {str(error).splitlines()[0]}") from error
    return encoder.eval()
