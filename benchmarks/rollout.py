"""Rollout throughput: policy-driven env steps against the bare env, and two workers against one.

    python benchmarks/rollout.py [--task reach] [--steps 150] [--episodes 4]

``env_steps_per_s``: the MLP policy (lifted CPU encoder, LoRA r = 2, point-cloud observations)
stepping one env in this process; ``env_limit_steps_per_s``: the same wrapper stepping zero actions
(same run); ``ratio`` = policy / limit. ``workers2_speedup``: rollout throughput of
``lift3dvla.evaluation.evaluate`` with 2 worker processes over 1 (pool start-up included).
``policy_latency_ms``: one planning call of ``act`` (encoder + head) on one observation.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import lift3dvla.envs  # noqa: F401  (rendering set-up before MuJoCo)
import numpy as np
import torch
from lightning.pytorch import Trainer

sys.path.insert(0, os.path.dirname(__file__))
from common import median_ms, report  # noqa: E402

from lift3dvla.data.normalize import Normalizer  # noqa: E402
from lift3dvla.envs import ACTION_DIM, DEFAULT_CROP_BOX, STATE_DIM, MetaWorldPointCloudEnv  # noqa: E402
from lift3dvla.evaluation import evaluate  # noqa: E402
from lift3dvla.models import LiftedPointEncoder  # noqa: E402
from lift3dvla.training import SingleTaskPolicy  # noqa: E402

ENV = {"camera": "corner", "image_size": 224, "num_points": 1024, "crop_min": DEFAULT_CROP_BOX[0], "crop_max": DEFAULT_CROP_BOX[1]}


def build_policy(task: str) -> SingleTaskPolicy:
    encoder = LiftedPointEncoder(lora_rank=2, trainable="lora")
    policy = SingleTaskPolicy(encoder=encoder, state_dim=STATE_DIM, action_dim=ACTION_DIM, trained_tasks=[task], env=ENV)
    policy.state_normalizer.load_state_dict(Normalizer.from_stats([-1.0] * STATE_DIM, [1.0] * STATE_DIM).state_dict())
    policy.action_normalizer.load_state_dict(Normalizer.from_stats([-1.0] * ACTION_DIM, [1.0] * ACTION_DIM).state_dict())
    return policy.eval()


def steps_per_s(env: MetaWorldPointCloudEnv, act, steps: int) -> float:
    obs, _ = env.reset(seed=0)
    start = time.perf_counter()
    for _ in range(steps):
        obs, _, terminated, truncated, _ = env.step(act(obs))
        if terminated or truncated:
            obs, _ = env.reset()
    return steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="reach")
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--episodes", type=int, default=4, help="episodes per worker-count run (max 100 steps each)")
    args = parser.parse_args()
    torch.manual_seed(0)
    policy = build_policy(args.task)
    env = MetaWorldPointCloudEnv(args.task, **ENV)
    zero = np.zeros(ACTION_DIM, dtype=np.float32)
    limit = steps_per_s(env, lambda obs: zero, args.steps)
    policy.reset()
    with_policy = steps_per_s(env, policy.act, args.steps)
    obs, _ = env.reset(seed=1)

    def plan() -> None:
        policy.reset()
        policy.act(obs)

    latency = median_ms(plan, repeats=20)
    env.close()

    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "policy.ckpt")
        trainer = Trainer(accelerator="cpu", logger=False, enable_progress_bar=False)
        trainer.strategy.connect(policy)
        trainer.save_checkpoint(path, weights_only=True)
        rates = {}
        for workers in (1, 2):
            start = time.perf_counter()
            results = evaluate(path, [args.task], [0], args.episodes * workers, workers, max_steps=100, progress=False)
            rates[workers] = sum(r.steps for r in results) / (time.perf_counter() - start)
    report({
        "task": args.task, "threads": torch.get_num_threads(),
        "env_steps_per_s": with_policy, "env_limit_steps_per_s": limit, "ratio": with_policy / limit,
        "workers1_steps_per_s": rates[1], "workers2_steps_per_s": rates[2], "workers2_speedup": rates[2] / rates[1],
        "policy_latency_ms": latency,
    })


if __name__ == "__main__":
    main()
