"""Lift3D-VLA-dagger (single task): a point (or image) encoder's pooled feature and the normalised state
through a BatchNorm MLP to a chunk of actions (METHOD.md, "Single-task policy")."""

from __future__ import annotations

from typing import Literal

import torch

from lift3dvla.models.encoder import POOLINGS, EncoderOutput, LiftedPointEncoder, Pooling, pooled_dim
from lift3dvla.models.heads import MLPActionHead, TokenKeypoints, TokenPointNet, masked_mse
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
        keypoint_features: each keypoint also carries the mean token under its softmax (``TokenKeypoints``'s
            ``with_features``): with pooling "none", attention pooling over the tokens that keeps their positions.
            Measured on shelf-place: in two fits of three one keypoint locks onto the block, in the third none
            does (docs/results.md, "Stage 2: more demonstrations, and readouts that must use positions").
        keypoint_zero_init: the keypoints' scores start at zero (``TokenKeypoints``'s ``zero_init``): each
            keypoint starts on every token equally instead of on the few a random score picks out.
            Measured on shelf-place (one fit): no keypoint leaves the tokens' centroid, 4/50 (docs/results.md,
            "Stage 2: three fits on 50 demonstrations, a uniform start, twenty epochs").
        token_pointnet: also give the head a PointNet over the encoder's tokens and their positions, this
            wide (``TokenPointNet``: a shared MLP, then the max over tokens); 0 (the paper's): none. Not in the
            paper: PointNet's readout, which localises the block from its per-point features, over the lifted tokens.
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
        keypoint_features: bool = False,
        keypoint_zero_init: bool = False,
        token_pointnet: int = 0,
        env: dict | None = None,
        trained_tasks: list[str] | None = None,
    ) -> None:
        if observation not in ("points", "rgb"):
            raise ValueError(f"observation must be 'points' or 'rgb', got {observation!r}")
        if pooling not in POOLINGS:
            raise ValueError(f"pooling must be one of {', '.join(POOLINGS)}, got {pooling!r}")
        if observation == "rgb" and not isinstance(encoder, LiftedPointEncoder):
            raise ValueError("observation='rgb' needs a LiftedPointEncoder (its ViT encodes the images)")
        for name, value in (("keypoints", keypoints), ("token_pointnet", token_pointnet)):
            if value < 0 or (value and observation == "rgb"):
                raise ValueError(f"{name} must be >= 0, and 0 for observation 'rgb' (image patches have no 3D position), got {value}")
        for name, on in (("keypoint_features", keypoint_features), ("keypoint_zero_init", keypoint_zero_init)):
            if on and not keypoints:
                raise ValueError(f"{name} needs keypoints (> 0): it sets how each keypoint works")
        if pooling == "none" and not (keypoints or token_pointnet):
            raise ValueError("pooling 'none' leaves the head only the state: give it keypoints or token_pointnet (> 0), or another pooling")
        super().__init__(encoder, state_dim, action_dim, horizon, execute_steps, env, trained_tasks)
        self.observation, self.pooling = observation, pooling
        self.hidden_dim, self.num_layers, self.keypoint_temperature = hidden_dim, num_layers, keypoint_temperature
        self.keypoints = (TokenKeypoints(encoder.embed_dim, keypoints, keypoint_temperature, keypoint_features, keypoint_zero_init)
                          if keypoints else None)
        self.token_pointnet = TokenPointNet(encoder.embed_dim, token_pointnet) if token_pointnet else None
        feature_dim = (pooled_dim(encoder.embed_dim, pooling) + (self.keypoints.out_dim if keypoints else 0)
                       + token_pointnet)
        self.head = MLPActionHead(feature_dim + state_dim, action_dim, horizon, hidden_dim, num_layers)
        self.reset()

    @property
    def config(self) -> dict:
        return {**super().config, "observation": self.observation, "pooling": self.pooling,
                "hidden_dim": self.hidden_dim, "num_layers": self.num_layers,
                "keypoints": 0 if self.keypoints is None else self.keypoints.num_keypoints,
                "keypoint_temperature": self.keypoint_temperature,
                "keypoint_features": self.keypoints is not None and self.keypoints.with_features,
                "keypoint_zero_init": self.keypoints is not None and self.keypoints.zero_init,
                "token_pointnet": 0 if self.token_pointnet is None else self.token_pointnet.width}

    def needs_images(self) -> bool:
        return self.observation == "rgb"

    def encode(self, batch: dict) -> EncoderOutput:
        """The encoder's output for the batch's observations."""
        if self.observation == "rgb":
            return self.encoder.forward_image(self.encoder.normalize_images(batch["rgb"]))
        return self.encoder(batch["point_cloud"].float(), batch["camera_to_world"].float())

    def observed(self, out: EncoderOutput) -> torch.Tensor:
        """(B, F): what the head reads of the encoder's output: the pooled feature, then the keypoints and the
        token PointNet, if any."""
        readouts = [readout(out.tokens, out.positions) for readout in (self.keypoints, self.token_pointnet) if readout is not None]
        return torch.cat([out.pool(self.pooling), *readouts], dim=-1)

    def features(self, batch: dict) -> torch.Tensor:
        """(B, F + S): the observed feature and the normalised state."""
        return torch.cat([self.observed(self.encode(batch)), self.state_normalizer(batch["state"].float())], dim=-1)

    def predict_action_chunk(self, batch: dict) -> torch.Tensor:
        """(B, H, A) actions in the environment's units."""
        return self.action_normalizer.unnormalize(self.head(self.features(batch)))

    def compute_loss(self, batch: dict) -> torch.Tensor:
        """MSE on normalised actions over the valid steps of each chunk."""
        pred = self.head(self.features(batch))  # B H A
        target = self.action_normalizer(batch["action"][:, : self.horizon].float())
        return masked_mse(pred, target, batch["action_mask"][:, : self.horizon])
