"""Our policies behind MetaWorld's own ``metaworld.evaluation.Agent`` protocol, so MetaWorld's
evaluation harness can score lift3dvla checkpoints."""

from __future__ import annotations

import numpy as np
import torch

from lift3dvla.models.action_queue import ActionQueues
from lift3dvla.policies import Policy, observation_batch


class MetaWorldAgent:
    """``eval_action(observations)`` for a vector env of MetaWorldPointCloudEnvs (dict observations
    stacked over envs), ``reset(env_mask)`` at episode ends. Each env keeps its own action queue, so
    chunked policies re-plan per env; the envs that need a plan are planned in one batch."""

    def __init__(self, policy: Policy) -> None:
        self.policy = policy.eval()
        self.actions = ActionQueues(policy.execute_steps)

    def reset(self, env_mask: np.ndarray) -> None:
        self.actions.reset(list(env_mask))

    @torch.no_grad()
    def eval_action(self, observations: dict[str, np.ndarray]) -> np.ndarray:
        num_envs = len(next(iter(observations.values())))
        return np.clip(self.actions.pop(num_envs, lambda envs: self._plan(observations, envs)), -1.0, 1.0)

    def _plan(self, observations: dict[str, np.ndarray], envs: list[int]) -> torch.Tensor:
        """(len(envs), H, A): the chunks of the chosen envs, planned in one batch."""
        rows = [observation_batch({k: v[i] for k, v in observations.items()}, self.policy.device) for i in envs]
        batch = {k: [x for r in rows for x in r[k]] if isinstance(rows[0][k], list) else torch.cat([r[k] for r in rows])
                 for k in rows[0]}
        return self.policy.predict_action_chunk(batch)
