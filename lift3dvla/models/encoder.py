"""The lifted encoder: one timm ViT for point tokens (through the virtual-plane embedding) and images."""

from __future__ import annotations

from pathlib import Path
from typing import Literal, NamedTuple, get_args

import torch
from torch import nn

from lift3dvla.geometry.workspace import METAWORLD_WORKSPACE
from lift3dvla.models.backbone import ScratchGrid, add_lora, create_vit, merge_lora, positional_grid
from lift3dvla.models.lifting import FaceOrientation, FrontView, VirtualPlaneEmbedding
from lift3dvla.models.tokenizer import PointTokenizer
from lift3dvla.models.workspace import WorkspaceNormalization

Trainable = Literal["all", "lift3d", "lora+tokenizer", "lora", "none"]
TRAINABLE_SETS = get_args(Trainable)
DEFAULT_WORKSPACE = METAWORLD_WORKSPACE
EXPORT_FORMAT = "lift3dvla.encoder/1"


Pooling = Literal["encoder", "mean", "max", "mean_max", "none"]
POOLINGS = get_args(Pooling)


class EncoderOutput(NamedTuple):
    """tokens: (B, T, D) per-token features (no prefix tokens); pooled: (B, D) the backbone's pooling;
    positions: (B, T, 3) where each token is, in workspace units (a lifted token's group centre, a PointNet
    feature's point), None for image patches."""

    tokens: torch.Tensor
    pooled: torch.Tensor
    positions: torch.Tensor | None = None

    def pool(self, pooling: Pooling) -> torch.Tensor:
        """One feature per observation: "encoder" (the backbone's own: the ViT's CLS token, PointNet's
        max-pool), "mean" or "max" over the tokens, "mean_max" (both, concatenated: 2 D), or "none" (no feature:
        (B, 0), for a head that reads the tokens otherwise, e.g. ``TokenKeypoints``)."""
        if pooling == "encoder":
            return self.pooled
        if pooling == "mean":
            return self.tokens.mean(1)
        if pooling == "max":
            return self.tokens.amax(1)
        if pooling == "mean_max":
            return torch.cat([self.tokens.mean(1), self.tokens.amax(1)], dim=-1)
        if pooling == "none":
            return self.tokens.new_zeros(self.tokens.shape[0], 0)
        raise ValueError(f"pooling must be one of {', '.join(POOLINGS)}, got {pooling!r}")


def pooled_dim(embed_dim: int, pooling: Pooling) -> int:
    """The width of ``EncoderOutput.pool(pooling)`` for tokens of width ``embed_dim``."""
    return {"mean_max": 2 * embed_dim, "none": 0}.get(pooling, embed_dim)


class LiftedPointEncoder(nn.Module):
    """A 2D ViT that encodes point clouds (Lift3D-VLA's 2D model lifting) and, through the same blocks,
    RGB images (the baseline path).

    Args:
        backbone: timm model name. CPU default: a width-192, 3-head ViT cut to ``depth`` = 6 blocks,
            trained from scratch. Paper: e.g. ``vit_base_patch16_clip_224`` with ``pretrained_path``.
        pretrained_path: local weights file or directory (never downloaded).
        depth: keep the first ``depth`` blocks (None: all).
        num_groups, group_size: tokenizer G and k.
        workspace_min, workspace_max: the world box centres are normalised by (the data's crop box).
        front_view: "camera" (Lift3D-VLA) or "fixed" (Lift3D) virtual-cube orientation.
        faces: how the cube faces read the grid: "consistent" (every axis survives the mean) or
            "outside" (mirrored opposite faces, blind to the sign of the depth axis; see lifting.py).
        scratch_grid: the fixed grid of a from-scratch ViT: "oriented" or "axis" (MAE's); see backbone.py.
        lora_rank, lora_alpha, lora_dropout: LoRA on attention (rank 0: none).
        trainable: which parameters learn: "all", "lift3d" (Lift3D's public fine-tuning set: LoRA, the
            tokenizer, the class token and every norm; the class token's position adds to the token,
            so training the token covers both), "lora+tokenizer" (GC-MAE on a pretrained backbone),
            "lora" (the paper's policy fine-tuning) or "none".
        image_path: whether images go through this encoder (the RGB baseline): only then can the patch
            embedding learn, since point tokens bypass it (and DDP refuses parameters without gradients).
        centre_embedding: add a linear embedding of each token's centre (workspace units) to its PE_3D,
            zero at first (``add_centre_embedding``), learning with the tokenizer. Not in the paper: PE_3D
            is a mean of sinusoids of the centre, and a policy head fitted on 20 demonstrations reads
            positions between theirs poorly through it. Measured on shelf-place: no gain in success
            (docs/results.md, "Stage 2: where the block is").
        offset_scale: the tokenizer's point MLP reads the points' offsets from their centre times this. A
            CPU-preset group's offsets are ~0.1 workspace units, so at 1 the first layer's products are a
            third of its biases and the tokens differ little from each other (docs/results.md, "Stage 2:
            where the block is").
        absolute_points: the tokenizer's point MLP also reads each point's coordinates beside its offset
            (``PointGroupEmbed.add_absolute_inputs``), zero at first (``add_absolute_points``), learning with
            the tokenizer. Not in the paper: the token then carries where its points are, not only where
            FPS put its centre. Measured on shelf-place: no gain in success (same section).
    """

    def __init__(
        self,
        backbone: str = "vit_tiny_patch16_224",
        pretrained_path: str | None = None,
        depth: int | None = 6,
        num_groups: int = 128,
        group_size: int = 32,
        workspace_min: tuple[float, float, float] = DEFAULT_WORKSPACE[0],
        workspace_max: tuple[float, float, float] = DEFAULT_WORKSPACE[1],
        front_view: FrontView = "camera",
        faces: FaceOrientation = "consistent",
        scratch_grid: ScratchGrid = "oriented",
        lora_rank: int = 0,
        lora_alpha: float | None = None,
        lora_dropout: float = 0.0,
        trainable: Trainable = "all",
        image_path: bool = False,
        centre_embedding: bool = False,
        absolute_points: bool = False,
        offset_scale: float = 1.0,
    ) -> None:
        super().__init__()
        if trainable not in TRAINABLE_SETS:
            raise ValueError(f"trainable must be one of {TRAINABLE_SETS}, got {trainable!r}")
        if trainable in ("lora", "lora+tokenizer", "lift3d") and lora_rank < 1:
            raise ValueError(f"trainable={trainable!r} needs LoRA: set lora_rank >= 1 (got {lora_rank})")
        # The architecture as built: fixed for the encoder's life, the part of ``config`` nothing changes.
        self._architecture = {
            "backbone": backbone, "depth": depth, "num_groups": num_groups, "group_size": group_size,
            "workspace_min": workspace_min, "workspace_max": workspace_max, "front_view": front_view, "faces": faces,
            "scratch_grid": scratch_grid, "image_path": image_path, "centre_embedding": False,
            "absolute_points": False, "offset_scale": offset_scale,
        }
        self.pretrained_path = pretrained_path  # where the ViT's weights came from (None: from scratch)
        self.vit = create_vit(backbone, pretrained_path, depth, scratch_grid)
        self.image_path = image_path
        self.embed_dim = self.vit.embed_dim
        self.tokenizer = PointTokenizer(self.embed_dim, num_groups, group_size, offset_scale=offset_scale)
        self.workspace = WorkspaceNormalization(workspace_min, workspace_max)
        self.lifting = VirtualPlaneEmbedding(*self.workspace.box, front_view, faces)
        self.centre_embed: nn.Linear | None = None
        if centre_embedding:
            self.add_centre_embedding()
        if absolute_points:
            self.add_absolute_points()
        self.lora_rank, self.lora_alpha, self.lora_dropout = 0, None, 0.0
        if lora_rank > 0:
            self.replace_lora(lora_rank, lora_alpha, lora_dropout)
        self.trainable = trainable
        self.set_trainable(trainable)

    @property
    def config(self) -> dict:
        """Everything needed to rebuild this encoder (``from_config``; exports and policy checkpoints store
        it), read from the encoder as it is now: its architecture, where its weights came from, its LoRA
        (``replace_lora``) and what learns (``set_trainable``). The encoder is its one owner."""
        return {
            **self._architecture, "pretrained_path": self.pretrained_path, "lora_rank": self.lora_rank,
            "lora_alpha": self.lora_alpha, "lora_dropout": self.lora_dropout, "trainable": self.trainable,
        }

    @property
    def fixed_grid(self) -> bool:
        """The sine-cosine grid of a from-scratch ViT never learns."""
        return self.pretrained_path is None

    def replace_lora(self, rank: int, alpha: float | None = None, dropout: float = 0.0) -> None:
        """Fresh LoRA of ``rank`` on the attention: adapters the encoder already has are first merged into
        the weights (same function, plain layers), as the paper fine-tunes a stage-1 encoder with a new rank."""
        if self.lora_rank:
            merge_lora(self.vit)
        add_lora(self.vit, rank, alpha, dropout)
        self.lora_rank, self.lora_alpha, self.lora_dropout = rank, alpha, dropout

    def add_centre_embedding(self) -> None:
        """The linear centre embedding (``centre_embedding``), zero-initialised: the encoder computes what
        it computed before (a stage-1 encoder loaded for fine-tuning keeps its function) until it learns.
        Its parameters learn with the tokenizer's (``set_trainable``)."""
        if self.centre_embed is None:
            self.centre_embed = nn.Linear(3, self.embed_dim)
            nn.init.zeros_(self.centre_embed.weight)
            nn.init.zeros_(self.centre_embed.bias)
            self._record_addition("centre_embedding")

    def add_absolute_points(self) -> None:
        """The tokenizer's inputs for the points' coordinates (``absolute_points``), zero-initialised: the
        encoder computes what it computed before until they learn, with the tokenizer."""
        if self.tokenizer.embed.absolute is None:
            self.tokenizer.embed.add_absolute_inputs()
            self._record_addition("absolute_points")

    def _record_addition(self, name: str) -> None:
        """After adding the parameters of option ``name``: the architecture records it, and the trainable
        set, once declared, covers the new parameters too."""
        self._architecture[name] = True
        if hasattr(self, "trainable"):
            self.set_trainable(self.trainable)

    @property
    def num_prefix_tokens(self) -> int:
        return self.vit.num_prefix_tokens

    def set_trainable(self, trainable: Trainable) -> None:
        """Turn requires_grad on exactly for the declared set (a fixed sine-cosine grid stays fixed)."""
        if trainable not in TRAINABLE_SETS:
            raise ValueError(f"trainable must be one of {TRAINABLE_SETS}, got {trainable!r}")
        for name, param in self.named_parameters():
            is_lora, is_tokenizer = "lora_" in name, name.startswith(("tokenizer.", "centre_embed."))
            is_lift3d = name in ("vit.cls_token", "vit.reg_token") or ".norm" in name or name.startswith("vit.norm")
            param.requires_grad = {
                "all": True,
                "lift3d": is_lora or is_tokenizer or is_lift3d,
                "lora+tokenizer": is_lora or is_tokenizer,
                "lora": is_lora,
                "none": False,
            }[trainable]
        if self.fixed_grid:
            self.vit.pos_embed.requires_grad_(False)
        if not self.image_path:
            self.vit.patch_embed.requires_grad_(False)
        self.trainable = trainable

    def normalize_points(self, points: torch.Tensor) -> torch.Tensor:
        """World-frame points (..., 3) -> workspace units (centre at 0, the box's longest half-side = 1)."""
        return self.workspace(points)

    def positional_grid(self) -> torch.Tensor:
        """(D, h, w): the 2D grid the point tokens are lifted into."""
        return positional_grid(self.vit)

    def lifted_positions(self, centers: torch.Tensor, camera_to_world: torch.Tensor | None) -> torch.Tensor:
        """centers: (B, G, 3) in workspace units -> PE_3D (B, G, D), plus the centre embedding if any."""
        positions = self.lifting(centers, self.positional_grid(), camera_to_world)
        return positions if self.centre_embed is None else positions + self.centre_embed(centers)

    def encode_tokens(self, tokens: torch.Tensor, positions: torch.Tensor) -> EncoderOutput:
        """Run the ViT blocks on any subset of point tokens (e.g. GC-MAE's visible ones).

        tokens, positions: (B, T, D) -> EncoderOutput with tokens (B, T, D).
        """
        vit = self.vit
        batch = tokens.shape[0]
        prefix = [t.expand(batch, -1, -1) for t in (vit.cls_token, vit.reg_token) if t is not None]
        if prefix and not vit.no_embed_class:
            prefix = [torch.cat(prefix, 1) + vit.pos_embed[:, : vit.num_prefix_tokens]]
        x = torch.cat([*prefix, tokens + positions], dim=1)
        x = vit.norm(vit.blocks(vit.norm_pre(vit.pos_drop(x))))
        return EncoderOutput(x[:, vit.num_prefix_tokens :], vit.forward_head(x, pre_logits=True))

    def forward(self, points: torch.Tensor, camera_to_world: torch.Tensor | None = None) -> EncoderOutput:
        """points: (B, N, 3) world frame, camera_to_world: (B, 4, 4) -> tokens (B, G, D), pooled (B, D)."""
        tokens, centers, _ = self.tokenizer(self.normalize_points(points))
        return self.encode_tokens(tokens, self.lifted_positions(centers, camera_to_world))._replace(positions=centers)

    def normalize_images(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) in [0, 1] -> the backbone's input normalisation (its pretrained mean / std)."""
        cfg = self.vit.pretrained_cfg or {}
        mean = images.new_tensor(cfg.get("mean", (0.5, 0.5, 0.5))).view(1, 3, 1, 1)
        std = images.new_tensor(cfg.get("std", (0.5, 0.5, 0.5))).view(1, 3, 1, 1)
        return (images - mean) / std

    def forward_image(self, images: torch.Tensor) -> EncoderOutput:
        """images: (B, 3, H, W) normalised for the backbone -> tokens (B, h*w, D), pooled (B, D)."""
        x = self.vit.forward_features(images)
        return EncoderOutput(x[:, self.vit.num_prefix_tokens :], self.vit.forward_head(x, pre_logits=True))

    def export(self) -> dict:
        """The encoder alone: its weights and the config that rebuilds it (``lift3dvla.models.load_encoder`` reads this)."""
        return {"format": EXPORT_FORMAT, "config": dict(self.config), "state_dict": self.state_dict()}

    def save_export(self, path: str | Path) -> None:
        torch.save(self.export(), path)

    @classmethod
    def from_config(cls, config: dict) -> "LiftedPointEncoder":
        """The architecture ``config`` describes, with LoRA and trainable set as recorded, ready for its
        weights: nothing is read from ``pretrained_path`` (the weights come from an export or checkpoint)."""
        encoder = cls(**{**config, "pretrained_path": None, "trainable": "all"})
        encoder.pretrained_path = config.get("pretrained_path")  # recorded, not read
        encoder.set_trainable(config.get("trainable", "all"))
        return encoder
