"""Executing action chunks: a policy plans H actions at once and runs the first ``execute_steps`` of
them before it plans again (LeRobot's action queue). One queue per environment, so a batch of
environments re-plans only those whose queue ran out, in one forward pass."""

from __future__ import annotations

from collections import deque
from typing import Callable, Sequence

import numpy as np
import torch


class ActionQueues:
    """The planned actions of ``num_envs`` environments (one for a single policy's ``act``)."""

    def __init__(self, execute_steps: int) -> None:
        self.execute_steps = execute_steps
        self.queues: list[deque] = []

    def reset(self, done: Sequence[bool] | None = None) -> None:
        """Empty every queue (``done`` None), or those of the environments marked done."""
        if done is None:
            self.queues = []
            return
        if len(self.queues) != len(done):
            self.queues = [deque() for _ in done]
        for queue, finished in zip(self.queues, done):
            if finished:
                queue.clear()

    def pop(self, num_envs: int, plan: Callable[[list[int]], torch.Tensor]) -> np.ndarray:
        """Each environment's next action (num_envs, A), float32. ``plan(envs)`` gives action chunks
        (len(envs), H, A) for the environments whose queue is empty; their first ``execute_steps``
        steps are queued."""
        if len(self.queues) != num_envs:
            self.queues = [deque() for _ in range(num_envs)]
        need = [i for i, queue in enumerate(self.queues) if not queue]
        if need:
            chunks = plan(need)[:, : self.execute_steps].float().cpu().numpy()  # E S A
            for i, chunk in zip(need, chunks):
                self.queues[i].extend(chunk)
        return np.stack([queue.popleft() for queue in self.queues])
