"""Rebuild a policy from its Lightning checkpoint alone, without running code from the file."""

from __future__ import annotations

from pathlib import Path

from lift3dvla.errors import first_line
from lift3dvla.models import load_encoder
from lift3dvla.models.files import ENCODER_CLASSES, policy_encoder, read_weights_file
from lift3dvla.training import LayerwiseVLA, SingleTaskPolicy

# The policy classes a checkpoint may name (looked up here, never imported from the file's words).
POLICY_CLASSES = {f"{c.__module__}.{c.__qualname__}": c for c in (SingleTaskPolicy, LayerwiseVLA)}

__all__ = ["POLICY_CLASSES", "load_encoder", "load_policy", "read_policy_checkpoint"]


def read_policy_checkpoint(path: str | Path) -> dict:
    """The checkpoint dict at ``path``, read without running code, once its policy and encoder classes
    are known ones; else a one-line ValueError naming the file (checked before any rollout starts)."""
    checkpoint = read_weights_file(path, "checkpoint")
    if "policy_class" not in checkpoint:
        kind = "; it is a GC-MAE checkpoint, an encoder" if "encoder_export" in checkpoint else ""
        raise ValueError(f"checkpoint {path} is not a lift3dvla policy checkpoint (no 'policy_class'){kind}: "
                         "give a policy checkpoint written by lift3dvla fit")
    for field, classes in (("policy_class", POLICY_CLASSES), ("encoder_class", ENCODER_CLASSES)):
        if checkpoint.get(field) not in classes:
            raise ValueError(f"checkpoint {path}: {field} {checkpoint.get(field)!r} is not one of {', '.join(classes)}")
    return checkpoint


def load_policy(path: str | Path, map_location: str = "cpu"):
    """A policy LightningModule in eval mode, with its normalisers, from ``path``.

    The stage-1 encoder is rebuilt from the config stored in the checkpoint, so the file it was first
    loaded from need not exist any more. Only tensors and plain data are read (``weights_only``).
    """
    checkpoint = read_policy_checkpoint(path)
    cls = POLICY_CLASSES[checkpoint["policy_class"]]
    encoder = policy_encoder(checkpoint, path)
    try:
        policy = cls.load_from_checkpoint(path, map_location=map_location, weights_only=True, encoder_path=None, encoder=encoder)
    except (RuntimeError, TypeError, KeyError) as error:
        raise ValueError(f"checkpoint {path} does not rebuild its {cls.__name__}: {first_line(error)}") from None
    policy.eval()
    return policy
