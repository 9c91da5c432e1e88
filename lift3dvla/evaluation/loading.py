"""Rebuild a policy from its Lightning checkpoint alone, without running code from the file."""

from __future__ import annotations

from pathlib import Path

from lift3dvla.errors import first_line
from lift3dvla.models import load_encoder
from lift3dvla.models.files import ENCODER_CLASSES, policy_encoder, read_weights_file
from lift3dvla.policies import POLICY_CLASSES, Policy, upgrade_checkpoint
from lift3dvla.policies.checkpoint import PREFIX

__all__ = ["POLICY_CLASSES", "load_encoder", "load_policy", "read_policy_checkpoint"]


def read_policy_checkpoint(path: str | Path) -> dict:
    """The checkpoint dict at ``path``, read without running code, once its policy and encoder classes
    are known ones (``lift3dvla.policies.checkpoint``), in today's format (one written before #16 is
    converted); else a one-line ValueError naming the file (checked before any rollout starts)."""
    checkpoint = read_weights_file(path, "checkpoint")
    if "policy_class" not in checkpoint:
        kind = "; it is a GC-MAE checkpoint, an encoder" if "encoder_export" in checkpoint else ""
        raise ValueError(f"checkpoint {path} is not a lift3dvla policy checkpoint (no 'policy_class'){kind}: "
                         "give a policy checkpoint written by lift3dvla fit")
    checkpoint = upgrade_checkpoint(checkpoint, path)
    if checkpoint.get("encoder_class") not in ENCODER_CLASSES:
        raise ValueError(f"checkpoint {path}: encoder_class {checkpoint.get('encoder_class')!r} is not one of {', '.join(ENCODER_CLASSES)}")
    return checkpoint


def run_checkpoint(path: str | Path) -> Path:
    """A run directory's last checkpoint (``<run>/checkpoints/last.ckpt``), or ``path`` itself if it is a file."""
    path = Path(path)
    return path / "checkpoints" / "last.ckpt" if path.is_dir() else path


def load_policy(path: str | Path, map_location: str = "cpu") -> Policy:
    """The policy (``lift3dvla.policies``) in eval mode, with its normalisers, from ``path``.

    The encoder and the policy are rebuilt from the configs stored in the checkpoint, and the weights
    loaded from it, so the stage-1 file the policy was first built from need not exist any more. Only
    tensors and plain data are read (``weights_only``).
    """
    checkpoint = read_policy_checkpoint(path)
    cls = POLICY_CLASSES[checkpoint["policy_class"]]
    encoder = policy_encoder(checkpoint, path)
    state = {k.removeprefix(PREFIX): v for k, v in checkpoint["state_dict"].items() if k.startswith(PREFIX)}
    try:
        policy = cls.from_config(checkpoint["policy_config"], encoder)
        policy.load_state_dict(state)
    except (RuntimeError, TypeError, KeyError, ValueError) as error:
        raise ValueError(f"checkpoint {path} does not rebuild its {cls.__name__}: {first_line(error)}") from None
    return policy.to(map_location).eval()
