"""Our policies behind MetaWorld's own ``metaworld.evaluation.Agent`` protocol, so MetaWorld's
evaluation harness can score lift3dvla checkpoints."""

from __future__ import annotations

from collections import deque

import numpy as np
import torch

from lift3dvla.training.policy import observation_batch


class MetaWorldAgent:
    """``eval_action(observations)`` for a vector env of MetaWorldPointCloudEnvs (dict observations
    stacked over envs), ``reset(env_mask)`` at episode ends. Each env keeps its own action queue, so
    chunked policies re-plan per env; the envs that need a plan are planned in one batch."""

    def __init__(self, policy) -> None:
        self.policy = policy.eval()
        self.queues: list[deque] = []

    def reset(self, env_mask: np.ndarray) -> None:
        if len(self.queues) != len(env_mask):
            self.queues = [deque() for _ in env_mask]
        for i, done in enumerate(env_mask):
            if done:
                self.queues[i].clear()

    @torch.no_grad()
    def eval_action(self, observations: dict[str, np.ndarray]) -> np.ndarray:
        num_envs = len(next(iter(observations.values())))
        if len(self.queues) != num_envs:
            self.queues = [deque() for _ in range(num_envs)]
        need = [i for i in range(num_envs) if not self.queues[i]]
        if need:
            rows = [observation_batch({k: v[i] for k, v in observations.items()}, self.policy.device) for i in need]
            batch = {k: [x for r in rows for x in r[k]] if isinstance(rows[0][k], list) else torch.cat([r[k] for r in rows])
                     for k in rows[0]}
            chunks = self.policy.predict_action_chunk(batch)[:, : self.policy.execute_steps].float().cpu().numpy()
            for i, chunk in zip(need, chunks):
                self.queues[i].extend(chunk)
        return np.clip(np.stack([q.popleft() for q in self.queues]), -1.0, 1.0)
