"""Reading weight files a user hands us without running code from them.

Every checkpoint and encoder file is read with ``torch.load(weights_only=True)``: tensors and plain
containers (dict, list, str, numbers) only, never pickled objects, whose loading can run any code.
Our own files hold nothing else: configs are stored as plain data and classes by name, looked up in
allow-lists (``ENCODER_CLASSES`` here, ``lift3dvla.policies.checkpoint.POLICY_CLASSES``), never imported
from the file's words.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import torch

from lift3dvla.errors import first_line
from lift3dvla.models.encoder import EXPORT_FORMAT, LiftedPointEncoder, Trainable
from lift3dvla.models.pointnet import PointNetEncoder

# The encoder classes a policy checkpoint may name (never imported from the file's words).
ENCODER_CLASSES = {f"{c.__module__}.{c.__qualname__}": c for c in (LiftedPointEncoder, PointNetEncoder)}


def read_weights_file(path: str | Path, what: str) -> dict:
    """The dict inside ``path`` (a ``what``: "checkpoint", "encoder file", ...), read without running code.

    Raises FileNotFoundError or a one-line ValueError naming the file and what is wrong with it.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} {path} does not exist")
    if path.stat().st_size == 0:
        raise ValueError(f"{what} {path} is empty")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as error:
        # torch names the global it refused ("...unsupported GLOBAL posix.system..."); other unpickling
        # errors are bytes that are no pickle at all (random data, a damaged file).
        refused = [line.strip() for line in str(error).splitlines() if "GLOBAL" in line]
        if not refused:
            raise ValueError(f"{what} {path} cannot be read as a PyTorch file: damaged, or not a checkpoint") from None
        raise ValueError(
            f"{what} {path} holds pickled objects other than tensors and plain data, which could run code: refused "
            f"({refused[0][:160]}); lift3dvla's own files never hold any"
        ) from None
    except Exception as error:  # truncated, random bytes, text, another format
        raise ValueError(
            f"{what} {path} cannot be read as a PyTorch file ({type(error).__name__}): damaged, or not a checkpoint"
        ) from None
    if not isinstance(blob, dict):
        raise ValueError(f"{what} {path} holds a {type(blob).__name__}, not a lift3dvla checkpoint or export")
    return blob


def build_with_weights(cls: type, config: object, state_dict: object, source: str | Path) -> torch.nn.Module:
    """``cls.from_config(config)`` with ``state_dict`` loaded; a config or weights that do not fit give a
    one-line ValueError naming ``source``."""
    if not isinstance(config, dict) or not isinstance(state_dict, dict):
        raise ValueError(f"{source}: its encoder record has no config and weights (a damaged or foreign file)")
    try:
        module = cls.from_config(config)
    except (TypeError, ValueError, KeyError) as error:
        raise ValueError(f"{source}: its config does not build a {cls.__name__}: {first_line(error)}") from None
    try:
        module.load_state_dict(state_dict)
    except RuntimeError as error:
        raise ValueError(f"{source}: weights do not match their own config: {first_line(error)}") from None
    return module


def policy_encoder(checkpoint: dict, source: str | Path) -> LiftedPointEncoder | PointNetEncoder:
    """The encoder of a policy checkpoint (``encoder_class``, ``encoder_config`` and the encoder's entries
    of its ``state_dict``: ``policy.encoder.``, or ``encoder.`` in checkpoints written before #16), built
    from the allow-list and loaded."""
    if checkpoint.get("encoder_class") not in ENCODER_CLASSES:
        raise ValueError(f"{source}: encoder class {checkpoint.get('encoder_class')!r} is not one of {', '.join(ENCODER_CLASSES)}")
    weights = checkpoint.get("state_dict")
    if not isinstance(weights, dict):
        raise ValueError(f"{source}: its state_dict is not a dict of tensors (a damaged or foreign file)")
    prefix = "policy.encoder." if any(str(k).startswith("policy.encoder.") for k in weights) else "encoder."
    state = {k.removeprefix(prefix): v for k, v in weights.items() if k.startswith(prefix)}
    return build_with_weights(ENCODER_CLASSES[checkpoint["encoder_class"]], checkpoint.get("encoder_config"), state, source)


def load_encoder(path: str | Path) -> LiftedPointEncoder | PointNetEncoder:
    """The point encoder inside any of our files, in eval mode: an encoder export (``encoder.pt``), a
    GC-MAE checkpoint (its ``encoder_export``), or a policy checkpoint (its lifted or PointNet encoder)."""
    blob = read_weights_file(path, "encoder file")
    if "encoder_export" in blob:  # a GC-MAE Lightning checkpoint
        blob = blob["encoder_export"]
    if isinstance(blob, dict) and blob.get("format") == EXPORT_FORMAT:
        encoder = build_with_weights(LiftedPointEncoder, blob.get("config"), blob.get("state_dict"), path)
    elif isinstance(blob, dict) and "encoder_class" in blob and "state_dict" in blob:  # a policy checkpoint
        encoder = policy_encoder(blob, path)
    else:
        raise ValueError(
            f"{path} is not a lift3dvla encoder export (format {EXPORT_FORMAT!r}), GC-MAE checkpoint or policy checkpoint"
        )
    return encoder.eval()


def load_lifted_encoder(
    path: str | Path,
    trainable: Trainable | None = None,
    lora_rank: int | None = None,
    lora_alpha: float | None = None,
    lora_dropout: float = 0.0,
    centre_embedding: bool = False,
    absolute_points: bool = False,
) -> LiftedPointEncoder:
    """A lifted encoder from any file ``load_encoder`` reads, ready for fine-tuning (train mode).

    ``lora_rank`` gives the encoder fresh LoRA of that rank (the paper's r = 2): adapters it already has
    (stage 1 on a pretrained backbone: GC-MAE's rank 8) are first merged into the weights, as the
    paper fine-tunes the pretrained encoder with a new rank. Unset, the file's adapters stay and
    keep learning. ``centre_embedding`` adds the encoder's linear centre embedding, zero at first, if
    the file has none, ``absolute_points`` the tokenizer's inputs for the points' coordinates, zero at
    first. ``trainable`` redeclares what learns; everything else comes from the file.
    """
    encoder = load_encoder(path)
    if not isinstance(encoder, LiftedPointEncoder):
        raise ValueError(f"{path} holds a {type(encoder).__name__}, not a lifted encoder (LiftedPointEncoder)")
    if lora_rank:
        encoder.replace_lora(lora_rank, lora_alpha, lora_dropout)
    if centre_embedding:
        encoder.add_centre_embedding()
    if absolute_points:
        encoder.add_absolute_points()
    encoder.set_trainable(trainable or encoder.trainable)
    return encoder.train()
