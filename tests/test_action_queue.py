"""The action queue every policy and MetaWorldAgent execute chunks through."""

from __future__ import annotations

import numpy as np
import torch

from lift3dvla.models.action_queue import ActionQueues


def test_only_empty_queues_plan_and_each_runs_execute_steps_of_its_chunk():
    planned = []

    def plan(envs):  # env i's chunk: steps 10 * i + 0, 1, 2 (H = 3), action width 2
        planned.append(list(envs))
        return torch.tensor([[[10.0 * i + t] * 2 for t in range(3)] for i in envs])

    queues = ActionQueues(execute_steps=2)
    assert queues.pop(2, plan).tolist() == [[0, 0], [10, 10]] and planned == [[0, 1]]
    queues.reset([False, True])  # env 1's episode ended: only it plans again
    assert queues.pop(2, plan).tolist() == [[1, 1], [10, 10]] and planned[-1] == [1]
    assert queues.pop(2, plan).tolist() == [[0, 0], [11, 11]] and planned[-1] == [0]  # step 2 of H = 3 never runs
    queues.reset()
    assert queues.pop(1, plan).dtype == np.float32 and planned[-1] == [0]
