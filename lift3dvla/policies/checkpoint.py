"""What a policy checkpoint holds besides the weights, the policy classes it may name, and the
conversion of checkpoints written before the policies left ``lift3dvla.training``.

Format 2 (``policy_format``, written since #16): ``policy_class`` and ``policy_config`` (plain data,
``Policy.config``) rebuild the policy around its encoder (``encoder_class``, ``encoder_config``); the
Lightning ``state_dict`` holds the policy under ``policy.``. Format 1 (no ``policy_format``) named the
LightningModule (``lift3dvla.training.policy.SingleTaskPolicy``, ``lift3dvla.training.vla.LayerwiseVLA``),
kept the policy's settings among its flat ``hyper_parameters`` and its weights at the top of the
``state_dict`` (the VLA's action model under ``head.``); ``upgrade_checkpoint`` converts one in memory,
so old checkpoints load, evaluate and resume.
"""

from __future__ import annotations

from pathlib import Path

from lift3dvla.policies.base import Policy
from lift3dvla.policies.mlp import MLPPolicy
from lift3dvla.policies.vla import VLAPolicy

POLICY_FORMAT = "lift3dvla.policy/2"
PREFIX = "policy."  # the LightningModules hold their policy as ``self.policy``


def qualified_name(cls: type) -> str:
    return f"{cls.__module__}.{cls.__qualname__}"


# The policy classes a checkpoint may name (looked up here, never imported from the file's words).
POLICY_CLASSES: dict[str, type[Policy]] = {qualified_name(c): c for c in (MLPPolicy, VLAPolicy)}
# Format 1 named the LightningModule that held the policy.
LEGACY_POLICY_CLASSES: dict[str, type[Policy]] = {
    "lift3dvla.training.policy.SingleTaskPolicy": MLPPolicy,
    "lift3dvla.training.vla.LayerwiseVLA": VLAPolicy,
}

# Format 1's flat VLA settings -> (group, field) of today's typed groups (the LightningModule's init
# arguments and, but for the optimiser, the policy's config).
_VLA_GROUPS = {
    "pretrained_path": ("llm", "pretrained_path"), "llm_layers": ("llm", "layers"), "llm_width": ("llm", "width"),
    "llm_heads": ("llm", "heads"), "llm_intermediate": ("llm", "intermediate"), "llm_lora_rank": ("llm", "lora_rank"),
    "max_instruction_tokens": ("llm", "max_instruction_tokens"), "num_action_layers": ("action_layers", "count"),
    "layer_stride": ("action_layers", "stride"), "train_timesteps": ("diffusion", "train_timesteps"),
    "inference_steps": ("diffusion", "inference_steps"), "use_cache": ("diffusion", "use_cache"),
    "lr": ("optimizer", "lr"), "weight_decay": ("optimizer", "weight_decay"), "warmup_fraction": ("optimizer", "warmup_fraction"),
}
# Format 1 hyperparameters that are no init arguments any more: the fit's record (now in the policy's
# config) and the VLA's projector sizes (now read from the encoder).
_RECORDED = ("env", "trained_tasks")
_DROPPED = (*_RECORDED, "point_dim", "num_point_tokens")
_POLICY_FIELDS = {
    MLPPolicy: ("state_dim", "action_dim", "observation", "pooling", "horizon", "execute_steps", "hidden_dim", "num_layers",
                "keypoints", "keypoint_temperature", "keypoint_features", "keypoint_zero_init", "token_pointnet"),
    VLAPolicy: ("state_dim", "action_dim", "llm", "action_layers", "horizon", "execute_steps", "diffusion", "image_tokens",
                "sample_seed"),
}


def policy_record(policy: Policy) -> dict:
    """The checkpoint entries (besides the weights) that rebuild ``policy`` without the files it was
    first built from (``lift3dvla.evaluation.load_policy``)."""
    return {
        "policy_format": POLICY_FORMAT,
        "policy_class": qualified_name(type(policy)),
        "policy_config": policy.config,
        "encoder_class": qualified_name(type(policy.encoder)),
        "encoder_config": dict(policy.encoder.config),
    }


def is_legacy(checkpoint: dict) -> bool:
    """A format-1 policy checkpoint (one ``upgrade_checkpoint`` converts)."""
    return "policy_format" not in checkpoint and checkpoint.get("policy_class") in LEGACY_POLICY_CLASSES


def policy_class(checkpoint: dict, source: str | Path) -> type[Policy]:
    """The allow-listed policy class a checkpoint of either format names; a one-line ValueError otherwise."""
    named = checkpoint.get("policy_class")
    if "policy_format" in checkpoint and checkpoint["policy_format"] != POLICY_FORMAT:
        raise ValueError(f"checkpoint {source}: policy_format {checkpoint['policy_format']!r} is not {POLICY_FORMAT!r}: "
                         "written by another lift3dvla version; load it with that version")
    classes = LEGACY_POLICY_CLASSES if "policy_format" not in checkpoint else POLICY_CLASSES
    if named not in classes:
        raise ValueError(f"checkpoint {source}: policy_class {named!r} is not one of {', '.join([*POLICY_CLASSES, *LEGACY_POLICY_CLASSES])}")
    return classes[named]


def upgrade_hyperparameters(cls: type[Policy], hparams: dict) -> dict:
    """Format 1's flat hyperparameters -> today's LightningModule init arguments (the VLA's grouped)."""
    if cls is not VLAPolicy:
        return {k: v for k, v in hparams.items() if k not in _DROPPED}
    out: dict = {}
    for key, value in hparams.items():
        if key in _VLA_GROUPS:
            group, field = _VLA_GROUPS[key]
            out.setdefault(group, {})[field] = value
        elif key not in _DROPPED:
            out[key] = value
    return out


def _upgrade_key(cls: type[Policy], key: str) -> str:
    if cls is VLAPolicy and key.startswith("head."):
        return PREFIX + "action_model." + key.removeprefix("head.")
    return PREFIX + key


def upgrade_state_dict(cls: type[Policy], state_dict: dict) -> dict:
    """Format 1's LightningModule keys -> today's (``policy.`` first; the VLA's ``head.`` is its ``action_model.``)."""
    return {_upgrade_key(cls, key): value for key, value in state_dict.items()}


def upgrade_checkpoint(checkpoint: dict, source: str | Path) -> dict:
    """A policy checkpoint in format 2: itself when it is, else the format-1 one converted (a new dict:
    the policy's class, config and weights' keys, the hyperparameters as today's init arguments)."""
    cls = policy_class(checkpoint, source)
    if not is_legacy(checkpoint):
        return checkpoint
    hparams, state_dict = checkpoint.get("hyper_parameters"), checkpoint.get("state_dict")
    if not isinstance(hparams, dict) or not isinstance(state_dict, dict):
        raise ValueError(f"checkpoint {source} is a lift3dvla policy checkpoint of the format before #16 without the "
                         "hyper_parameters and state_dict it converts from: save it again with the lift3dvla that wrote it "
                         "(trainer.save_checkpoint keeps both), or refit")
    grouped = upgrade_hyperparameters(cls, hparams)
    config = {k: grouped[k] for k in _POLICY_FIELDS[cls] if k in grouped}
    config.update({k: hparams.get(k) for k in _RECORDED})
    upgraded = {
        **checkpoint,
        "policy_format": POLICY_FORMAT,
        "policy_class": qualified_name(cls),
        "policy_config": config,
        "hyper_parameters": grouped,
        "state_dict": upgrade_state_dict(cls, state_dict),
    }
    if isinstance(checkpoint.get("current_model_state"), dict):  # a fit with EMA (Lightning's WeightAveraging) resumes from it
        upgraded["current_model_state"] = upgrade_state_dict(cls, checkpoint["current_model_state"])
    return upgraded
