"""Lift3D-VLA-dagger (single task): a point (or image) encoder's pooled feature and the normalised state
through a BatchNorm MLP to a chunk of actions (METHOD.md, "Single-task policy")."""

from __future__ import annotations

from typing import Literal

import torch

from lift3dvla.models.encoder import POOLINGS, LiftedPointEncoder, Pooling, pooled_dim
from lift3dvla.models.heads import MLPActionHead, TokenKeypoints, masked_mse
from lift3dvla.models.pointnet import PointNetEncoder
from lift3dvla.policies.base import Policy

Observation = Literal["points", "rgb"]


class MLPPolicy(Policy):
    """Pooled encoder feature + normalised state -> BatchNorm MLP -> a chunk of ``horizon`` actions.

    Args:
        encoder: a LiftedPointEncoder (stage 1, or fresh), a PointNetEncoder, or for ``observation``
            "rgb" a LiftedPointEncoder whose ViT encodes the images.
        state_dim, action_dim, horizon, execute_steps, env, trained_tasks: see ``Policy``.
        observation: "points" (point cloud + camera pose) or "rgb" (camera image).
        pooling: the observation feature the head reads. "encoder": the encoder's own pooled feature
            (the ViT's CLS token, as in the paper; PointNet's max-pool). "mean", "max" or "mean_max": of its
            output tokens. GC-MAE's losses train the point tokens only, so with an encoder pretrained from
            scratch the CLS token gets no direct signal (docs/results.md). "none": the head reads the
            keypoints (and the state) only.
        keypoints: also give the head this many keypoints of the encoder's tokens (``TokenKeypoints``: each a
            learned soft-argmax of the tokens' positions, 3 numbers). 0 (the paper's): none. Not in the paper:
            on 20 demonstrations the lifted policy's pooled feature locates the block to ~4 cm, PointNet's
            to ~1 cm, though a soft-argmax of its tokens can to ~1.4 cm. Measured on shelf-place: beside the
            pooled feature the keypoints stay at the tokens' centroid (docs/results.md, "Stage 2: reading
            the tokens by position").
        keypoint_temperature: the keypoints' softmax temperature at the start (it learns; ``TokenKeypoints``).
        hidden_dim, num_layers: the MLP head (paper: 3 x 256).
    """

    def __init__(
        self,
        encoder: LiftedPointEncoder | PointNetEncoder,
        state_dim: int,
        action_dim: int,
        observation: Observation = "points",
        pooling: Pooling = "encoder",
        horizon: int = 1,
        execute_steps: int = 1,
        hidden_dim: int = 256,
        num_layers: int = 3,
        keypoints: int = 0,
        keypoint_temperature: float = 1.0,
        env: dict | None = None,
        trained_tasks: list[str] | None = None,
    ) -> None:
        if observation not in ("points", "rgb"):
            raise ValueError(f"observation must be 'points' or 'rgb', got {observation!r}")
        if pooling not in POOLINGS:
            raise ValueError(f"pooling must be one of {', '.join(POOLINGS)}, got {pooling!r}")
        if observation == "rgb" and not isinstance(encoder, LiftedPointEncoder):
            raise ValueError("observation='rgb' needs a LiftedPointEncoder (its ViT encodes the images)")
        if keypoints < 0 or (keypoints and observation == "rgb"):
            raise ValueError(f"keypoints must be >= 0, and 0 for observation 'rgb' (image patches have no 3D position), got {keypoints}")
        if pooling == "none" and not keypoints:
            raise ValueError("pooling 'none' leaves the head only the state: give it keypoints (> 0) or another pooling")
        super().__init__(encoder, state_dim, action_dim, horizon, execute_steps, env, trained_tasks)
        self.observation, self.pooling = observation, pooling
        self.hidden_dim, self.num_layers, self.keypoint_temperature = hidden_dim, num_layers, keypoint_temperature
        self.keypoints = TokenKeypoints(encoder.embed_dim, keypoints, keypoint_temperature) if keypoints else None
        feature_dim = pooled_dim(encoder.embed_dim, pooling) + 3 * keypoints
        self.head = MLPActionHead(feature_dim + state_dim, action_dim, horizon, hidden_dim, num_layers)
        self.reset()

    @property
    def config(self) -> dict:
        return {**super().config, "observation": self.observation, "pooling": self.pooling,
                "hidden_dim": self.hidden_dim, "num_layers": self.num_layers,
                "keypoints": 0 if self.keypoints is None else self.keypoints.num_keypoints,
                "keypoint_temperature": self.keypoint_temperature}

    def needs_images(self) -> bool:
        return self.observation == "rgb"

    def features(self, batch: dict) -> torch.Tensor:
        """(B, F + S): the pooled observation feature (and the keypoints, if any) and the normalised state."""
        if self.observation == "rgb":
            out = self.encoder.forward_image(self.encoder.normalize_images(batch["rgb"]))
        else:
            out = self.encoder(batch["point_cloud"].float(), batch["camera_to_world"].float())
        observed = [out.pool(self.pooling)]
        if self.keypoints is not None:
            observed.append(self.keypoints(out.tokens, out.positions))
        return torch.cat([*observed, self.state_normalizer(batch["state"].float())], dim=-1)

    def predict_action_chunk(self, batch: dict) -> torch.Tensor:
        """(B, H, A) actions in the environment's units."""
        return self.action_normalizer.unnormalize(self.head(self.features(batch)))

    def compute_loss(self, batch: dict) -> torch.Tensor:
        """MSE on normalised actions over the valid steps of each chunk."""
        pred = self.head(self.features(batch))  # B H A
        target = self.action_normalizer(batch["action"][:, : self.horizon].float())
        return masked_mse(pred, target, batch["action_mask"][:, : self.horizon])
