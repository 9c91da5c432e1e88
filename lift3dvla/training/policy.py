"""Stage 2, single task: Lift3D-VLA-dagger, a frozen stage-1 encoder with LoRA and an MLP head."""

from __future__ import annotations

from typing import Literal, get_args

import numpy as np
import torch
from lightning.pytorch import LightningModule
from torch import nn

from lift3dvla.data.normalize import Normalizer
from lift3dvla.models import LiftedPointEncoder, MLPActionHead, PointNetEncoder, load_lifted_encoder
from lift3dvla.models.action_queue import ActionQueues
from lift3dvla.models.encoder import POOLINGS, Pooling, Trainable, pooled_dim
from lift3dvla.models.heads import masked_mse
from lift3dvla.training.optim import adamw_cosine

Observation = Literal["points", "rgb"]
LrSchedule = Literal["constant", "cosine"]


class PolicyMixin:
    """The policy contract every evaluator uses (LeRobot / diffusion_policy style):
    ``reset()``, ``act(observation) -> action``, ``predict_action_chunk(batch)``, ``compute_loss(batch)``.

    ``act`` takes the env wrapper's observation dict (numpy, unbatched), plans a chunk of actions
    and executes its first ``execute_steps`` before planning again. Inputs are never mutated.
    """

    execute_steps: int
    _actions: ActionQueues

    def reset(self) -> None:
        self._actions = ActionQueues(self.execute_steps)

    @torch.no_grad()
    def act(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        return self._actions.pop(1, lambda envs: self._plan(observation))[0]

    def _plan(self, observation: dict[str, np.ndarray]) -> torch.Tensor:
        self.eval()
        return self.predict_action_chunk(observation_batch(observation, self.device))  # 1 H A


def env_settings(store_attrs: dict) -> dict:
    """The env settings a store was collected with (camera, image size, point count, crop box)."""
    return {
        "camera": store_attrs["camera"]["name"],
        "image_size": int(store_attrs["camera"]["image_size"]),
        "num_points": int(store_attrs["num_points"]),
        "crop_min": tuple(store_attrs["crop_box"]["min"]),
        "crop_max": tuple(store_attrs["crop_box"]["max"]),
    }


def check_workspace(encoder: nn.Module, settings: dict) -> None:
    """A lifted encoder normalises world points by its workspace box (its lifting and GC-MAE features are
    in those units): refuse stores whose crop box is another, before any training step."""
    config = getattr(encoder, "config", {})
    if "workspace_min" not in config:  # PointNet: no workspace
        return
    encoder_box = (tuple(config["workspace_min"]), tuple(config["workspace_max"]))
    store_box = (tuple(settings["crop_min"]), tuple(settings["crop_max"]))
    if not np.allclose(encoder_box, store_box, atol=1e-6):
        raise ValueError(
            f"encoder workspace_min={list(encoder_box[0])}, workspace_max={list(encoder_box[1])} differ from the stores' "
            f"crop box crop_min={list(store_box[0])}, crop_max={list(store_box[1])}: use an encoder pretrained on "
            "stores collected with this crop box (or give a fresh encoder this workspace)"
        )


def observation_batch(observation: dict, device: torch.device | str = "cpu") -> dict:
    """The env wrapper's observation dict -> a batch of one, as the datasets give it (images
    (H, W, 3) uint8 -> (1, 3, H, W) float in [0, 1]; arrays -> float tensors; text -> a list)."""
    batch = {}
    for key, value in observation.items():
        if isinstance(value, str):
            batch[key] = [value]
        elif key == "rgb":
            batch[key] = torch.as_tensor(value, device=device).permute(2, 0, 1)[None].float().div_(255.0)
        else:
            batch[key] = torch.as_tensor(np.asarray(value), device=device)[None]
    return batch


def _check_execute_steps(execute_steps: int, horizon: int) -> None:
    if not 1 <= execute_steps <= horizon:
        raise ValueError(f"execute_steps must be in [1, horizon={horizon}], got {execute_steps}")


class DemonstrationPolicy(PolicyMixin, LightningModule):
    """What every policy trained on demonstration stores shares: the action-head build once the data's
    state and action sizes are known, normalisers and observation settings that travel with the
    checkpoint, the training/validation steps around ``compute_loss``, and the checkpoint record that
    ``lift3dvla.evaluation.load_policy`` rebuilds the policy from.

    Subclasses set ``self.encoder``, call ``_init_head`` at the end of ``__init__`` and implement
    ``make_head(state_dim, action_dim)``, ``predict_action_chunk(batch)`` and ``compute_loss(batch)``.
    """

    encoder: nn.Module
    head: nn.Module | None

    def make_head(self, state_dim: int, action_dim: int) -> nn.Module:
        raise NotImplementedError

    def _init_head(self, state_dim: int | None, action_dim: int | None) -> None:
        """The head now when the sizes are known (a reload), else at setup from the data."""
        self.head = None
        if state_dim is not None and action_dim is not None:
            self._build_head(state_dim, action_dim)
        self.reset()

    def _build_head(self, state_dim: int, action_dim: int) -> None:
        self.state_normalizer = Normalizer(state_dim)
        self.action_normalizer = Normalizer(action_dim)
        self.head = self.make_head(state_dim, action_dim)

    def configure_model(self) -> None:
        # Lightning's WeightAveraging callbacks (EMAWeightAveraging: the ``+ema`` rows) copy the module in
        # their own ``setup``, which runs before ours, calling this hook first: so the copy has the head and
        # the data's normalisers. Lightning calls it again after ``setup``; adopting the data twice changes nothing.
        if self._trainer is not None and self._trainer.state.fn is not None:
            self.setup(self._trainer.state.fn.value)

    def setup(self, stage: str) -> None:
        datamodule = getattr(self.trainer, "datamodule", None)
        if datamodule is None or getattr(datamodule, "action_normalizer", None) is None:
            if self.head is None:
                raise ValueError("state_dim and action_dim are unknown: give them, or train with an ActionChunkDataModule")
            return
        state_dim, action_dim = datamodule.state_normalizer.dim, datamodule.action_normalizer.dim
        if self.head is None:
            self._build_head(state_dim, action_dim)
            self.hparams.update(state_dim=state_dim, action_dim=action_dim)
        elif (self.hparams.state_dim, self.hparams.action_dim) != (state_dim, action_dim):
            raise ValueError(
                f"the data has state_dim={state_dim}, action_dim={action_dim} but the policy was built for "
                f"state_dim={self.hparams.state_dim}, action_dim={self.hparams.action_dim}"
            )
        if datamodule.horizon < self.hparams.horizon:
            raise ValueError(f"data horizon={datamodule.horizon} is shorter than the policy horizon={self.hparams.horizon}")
        if stage == "fit":  # normalisation statistics and observation settings travel with the checkpoint
            self.state_normalizer.load_state_dict(datamodule.state_normalizer.state_dict())
            self.action_normalizer.load_state_dict(datamodule.action_normalizer.state_dict())
            settings = [env_settings(store.attrs) for store in datamodule.stores]
            if any(s != settings[0] for s in settings):
                raise ValueError(
                    "the task stores were collected with different observation settings (camera, image size, points, "
                    f"crop box): {dict(zip(datamodule.tasks, settings))}; collect them alike to train one policy"
                )
            check_workspace(self.encoder, settings[0])
            self.hparams.update(env=settings[0], trained_tasks=list(datamodule.tasks))

    def env_kwargs(self) -> dict:
        """MetaWorldPointCloudEnv settings that reproduce the training observations."""
        if not self.hparams.get("env"):
            raise ValueError("this policy was never fitted on demonstration stores: its observation settings are unknown")
        return {**self.hparams.env, "rgb": self.needs_images()}

    def needs_images(self) -> bool:
        """Whether the policy reads the camera image (the env must render RGB for it)."""
        return False

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        loss = self.compute_loss(batch)
        self.log("train/loss", loss, prog_bar=True, batch_size=len(batch["state"]))
        return loss

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        self.log("val/loss", self.compute_loss(batch), batch_size=len(batch["state"]), sync_dist=True)

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        # Evaluators rebuild any policy from its checkpoint alone (lift3dvla.evaluation.load_policy),
        # without the stage-1 file it was built from.
        checkpoint["policy_class"] = f"{type(self).__module__}.{type(self).__qualname__}"
        checkpoint["encoder_class"] = f"{type(self.encoder).__module__}.{type(self.encoder).__qualname__}"
        checkpoint["encoder_config"] = dict(self.encoder.config)


class SingleTaskPolicy(DemonstrationPolicy):
    """Pooled encoder feature + normalised state -> BatchNorm MLP -> a chunk of ``horizon`` actions.

    Args:
        encoder_path: a stage-1 encoder export (``encoder.pt``) or GC-MAE checkpoint. It is loaded
            frozen with LoRA of rank ``lora_rank`` (paper: 2) and ``encoder_trainable`` ("lora").
        encoder: used when ``encoder_path`` is None: a fresh LiftedPointEncoder (the no-pretraining
            ablation; set its ``trainable``), a PointNetEncoder (the paper's PointNet row), or the
            lifted encoder's image path with ``observation: rgb`` (the RGB baseline).
        observation: "points" (point cloud + camera pose) or "rgb" (camera image).
        pooling: the observation feature the head reads. "encoder": the encoder's own pooled feature
            (the ViT's CLS token, as in the paper; PointNet's max-pool). "mean": the mean of its output
            tokens. GC-MAE's losses train the point tokens only, so with an encoder pretrained from
            scratch the CLS token gets no direct signal (docs/results.md).
        state_dim, action_dim: taken from the data module at setup when None (4 and 4 in MetaWorld;
            7 or 14 work alike).
        horizon, execute_steps: actions predicted per plan, and executed before planning again.
        lr: Adam's learning rate (paper: 1e-3). lr_schedule: "constant" (the paper's, for 100 epochs with
            the best of 20 rollout evaluations kept) or "cosine" (decayed to 0 over the fit, stepped every
            batch: the last epoch's weights stop moving, so a fit scored from its last checkpoint is not
            scored at a random point of its last-iterate noise; docs/results.md, "Stage-2 budget").
        hidden_dim, num_layers: the MLP head (paper: 3 x 256).
        trained_tasks, env: the training tasks and the observation settings of their stores (camera, image
            size, point count, crop box); recorded at fit time so rollouts reproduce them.
    """

    def __init__(
        self,
        encoder_path: str | None = None,
        encoder: LiftedPointEncoder | PointNetEncoder | None = None,
        observation: Observation = "points",
        pooling: Pooling = "encoder",
        lora_rank: int = 2,
        encoder_trainable: Trainable = "lora",
        state_dim: int | None = None,
        action_dim: int | None = None,
        horizon: int = 1,
        execute_steps: int = 1,
        hidden_dim: int = 256,
        num_layers: int = 3,
        lr: float = 1e-3,
        lr_schedule: LrSchedule = "constant",
        trained_tasks: list[str] | None = None,
        env: dict | None = None,
    ) -> None:
        super().__init__()
        if observation not in ("points", "rgb"):
            raise ValueError(f"observation must be 'points' or 'rgb', got {observation!r}")
        if pooling not in POOLINGS:
            raise ValueError(f"pooling must be one of {', '.join(POOLINGS)}, got {pooling!r}")
        if lr_schedule not in get_args(LrSchedule):
            raise ValueError(f"lr_schedule must be one of {', '.join(get_args(LrSchedule))}, got {lr_schedule!r}")
        _check_execute_steps(execute_steps, horizon)
        # The encoder is rebuilt from the config stored with each checkpoint (load_policy), not from hparams.
        self.save_hyperparameters(ignore=["encoder"])
        if encoder_path is not None:
            encoder = load_lifted_encoder(encoder_path, trainable=encoder_trainable, lora_rank=lora_rank or None)
        elif encoder is None:
            encoder = PointNetEncoder() if observation == "points" else None
        if encoder is None:
            raise ValueError("observation='rgb' needs `encoder`: a LiftedPointEncoder with image_path=True")
        if observation == "rgb" and not isinstance(encoder, LiftedPointEncoder):
            raise ValueError("observation='rgb' needs a LiftedPointEncoder (its ViT encodes the images)")
        self.encoder = encoder
        self.execute_steps = execute_steps
        self._init_head(state_dim, action_dim)

    def make_head(self, state_dim: int, action_dim: int) -> MLPActionHead:
        h = self.hparams
        return MLPActionHead(pooled_dim(self.encoder.embed_dim, h.pooling) + state_dim, action_dim, h.horizon, h.hidden_dim, h.num_layers)

    def needs_images(self) -> bool:
        return self.hparams.observation == "rgb"

    def features(self, batch: dict) -> torch.Tensor:
        """(B, F + S): the pooled observation feature and the normalised state."""
        if self.hparams.observation == "rgb":
            out = self.encoder.forward_image(self.encoder.normalize_images(batch["rgb"]))
        else:
            out = self.encoder(batch["point_cloud"].float(), batch["camera_to_world"].float())
        return torch.cat([out.pool(self.hparams.pooling), self.state_normalizer(batch["state"].float())], dim=-1)

    def predict_action_chunk(self, batch: dict) -> torch.Tensor:
        """(B, H, A) actions in the environment's units."""
        return self.action_normalizer.unnormalize(self.head(self.features(batch)))

    def compute_loss(self, batch: dict) -> torch.Tensor:
        """MSE on normalised actions over the valid steps of each chunk."""
        horizon = self.hparams.horizon
        pred = self.head(self.features(batch))  # B H A
        target = self.action_normalizer(batch["action"][:, :horizon].float())
        return masked_mse(pred, target, batch["action_mask"][:, :horizon])

    def configure_optimizers(self) -> torch.optim.Optimizer | dict:
        if self.hparams.lr_schedule == "cosine":  # AdamW without weight decay is Adam
            return adamw_cosine(self, self.hparams.lr, weight_decay=0.0, betas=(0.9, 0.999), warmup_fraction=0.0)
        return torch.optim.Adam([p for p in self.parameters() if p.requires_grad], lr=self.hparams.lr)
