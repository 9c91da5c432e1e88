"""The policy contract (LeRobot / diffusion_policy style) and what every policy trained on demonstration
stores shares: its encoder, its normalisers, the observation settings and tasks it was fitted on.

A policy is a plain ``nn.Module``: ``reset()``, ``act(observation) -> action``,
``predict_action_chunk(batch) -> (B, H, A)`` and ``compute_loss(batch) -> scalar``; its ``config``
(plain data) and ``from_config(config, encoder)`` rebuild it from a checkpoint
(``lift3dvla.policies.checkpoint``). Training wraps it in a thin LightningModule (``lift3dvla.training``);
evaluation uses it directly.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from lift3dvla.models.action_queue import ActionQueues
from lift3dvla.models.normalize import Normalizer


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


def check_execute_steps(execute_steps: int, horizon: int) -> None:
    if not 1 <= execute_steps <= horizon:
        raise ValueError(f"execute_steps must be in [1, horizon={horizon}], got {execute_steps}")


def check_workspace(encoder: nn.Module, settings: dict) -> None:
    """An encoder normalises world points by its workspace box (its lifting and GC-MAE features are in
    those units): refuse stores whose crop box is another, before any training step."""
    config = getattr(encoder, "config", {})
    if "workspace_min" not in config:
        return
    encoder_box = (tuple(config["workspace_min"]), tuple(config["workspace_max"]))
    store_box = (tuple(settings["crop_min"]), tuple(settings["crop_max"]))
    if not np.allclose(encoder_box, store_box, atol=1e-6):
        raise ValueError(
            f"encoder workspace_min={list(encoder_box[0])}, workspace_max={list(encoder_box[1])} differ from the stores' "
            f"crop box crop_min={list(store_box[0])}, crop_max={list(store_box[1])}: use an encoder pretrained on "
            "stores collected with this crop box (or give a fresh encoder this workspace)"
        )


class Policy(nn.Module):
    """An encoder, the state and action normalisers, and the contract around them.

    Args:
        encoder: the observation encoder (its ``config`` rebuilds it; see ``lift3dvla.models.files``).
        state_dim, action_dim: S and A, the data's sizes (4 and 4 in MetaWorld; 7 or 14 work alike).
        horizon, execute_steps: actions predicted per plan, and executed before planning again.
        env, trained_tasks: the observation settings of the training stores (camera, image size, point
            count, crop box) and their tasks, recorded by ``adopt_data`` so rollouts reproduce them.

    Subclasses build their head after this ``__init__``, call ``reset()`` last, and implement
    ``predict_action_chunk``, ``compute_loss`` and ``config``. Inputs are never mutated.
    """

    def __init__(
        self,
        encoder: nn.Module,
        state_dim: int,
        action_dim: int,
        horizon: int,
        execute_steps: int,
        env: dict | None = None,
        trained_tasks: list[str] | None = None,
    ) -> None:
        super().__init__()
        check_execute_steps(execute_steps, horizon)
        self.encoder = encoder
        self.state_normalizer = Normalizer(state_dim)
        self.action_normalizer = Normalizer(action_dim)
        self.horizon, self.execute_steps = horizon, execute_steps
        self.env = dict(env) if env else None
        self.trained_tasks = list(trained_tasks or [])

    @property
    def state_dim(self) -> int:
        return self.state_normalizer.dim

    @property
    def action_dim(self) -> int:
        return self.action_normalizer.dim

    @property
    def device(self) -> torch.device:
        return self.action_normalizer.low.device

    @property
    def config(self) -> dict:
        """Plain data that, with the encoder, rebuilds this policy (``from_config``)."""
        return {"state_dim": self.state_dim, "action_dim": self.action_dim, "horizon": self.horizon,
                "execute_steps": self.execute_steps, "env": self.env, "trained_tasks": list(self.trained_tasks)}

    @classmethod
    def from_config(cls, config: dict, encoder: nn.Module) -> Policy:
        return cls(encoder, **config)

    def adopt_data(self, states: torch.Tensor, actions: torch.Tensor, env: dict, tasks: list[str]) -> None:
        """What a fit on demonstration stores gives the policy at its start: the normalisers' statistics
        from the training frames (N, S) and (N, A), once (a fitted policy keeps its own; a resumed fit
        restores them from its checkpoint), and the stores' observation settings and tasks."""
        check_workspace(self.encoder, env)
        if not (bool(self.state_normalizer.fitted) and bool(self.action_normalizer.fitted)):
            self.state_normalizer.fit(states)
            self.action_normalizer.fit(actions)
        self.env, self.trained_tasks = dict(env), list(tasks)

    def env_kwargs(self) -> dict:
        """MetaWorldPointCloudEnv settings that reproduce the training observations."""
        if not self.env:
            raise ValueError("this policy was never fitted on demonstration stores: its observation settings are unknown")
        return {**self.env, "rgb": self.needs_images()}

    def needs_images(self) -> bool:
        """Whether the policy reads the camera image (the env must render RGB for it)."""
        return False

    def reset(self) -> None:
        self._actions = ActionQueues(self.execute_steps)

    @torch.no_grad()
    def act(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        """The env wrapper's observation dict (numpy, unbatched) -> one action (A,): plans a chunk and
        executes its first ``execute_steps`` before planning again."""
        return self._actions.pop(1, lambda envs: self._plan(observation))[0]

    def _plan(self, observation: dict[str, np.ndarray]) -> torch.Tensor:
        self.eval()
        return self.predict_action_chunk(observation_batch(observation, self.device))  # 1 H A

    def predict_action_chunk(self, batch: dict) -> torch.Tensor:
        """(B, H, A) actions in the environment's units."""
        raise NotImplementedError

    def compute_loss(self, batch: dict) -> torch.Tensor:
        """The training loss of a batch, on normalised actions over the valid steps of each chunk."""
        raise NotImplementedError
