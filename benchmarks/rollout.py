"""Rollout throughput: policy-driven env steps against the bare env, and two workers against one.

    python benchmarks/rollout.py [--policy mlp|vla] [--task reach] [--steps 150] [--episodes 4] [--chunk-only]

``env_steps_per_s``: the policy (``mlp``: lifted CPU encoder, LoRA r = 2, BatchNorm MLP; ``vla``: the
frozen encoder and the CPU LayerwiseVLA of configs/policy/vla-cpu.yaml) stepping one env in this
process; ``env_limit_steps_per_s``: the same wrapper stepping zero actions (same run); ``ratio`` =
policy / limit. ``workers2_speedup``: rollout throughput of ``lift3dvla.evaluation.evaluate`` with 2
worker processes over 1 (pool start-up included). ``policy_latency_ms``: one planning call of ``act``
(encoder + head) on one observation.

With ``--policy vla`` also, for the action model alone on one observation's prefix, timed round-robin:
``chunk_cached_ms`` (4-step DDIM reusing the prefix's keys and values, ``PrefixCache``),
``chunk_uncached_ms`` (4 full passes), ``full_forward_ms`` (one pass over prefix + suffix) and
``cached_over_forward`` (aim <= 1.3). ``--chunk-only`` (with ``--policy vla``) measures just these.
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
from common import interleaved_median_ms, median_ms, preset_model_args, report  # noqa: E402

from lift3dvla.envs import ACTION_DIM, DEFAULT_CROP_BOX, STATE_DIM, MetaWorldPointCloudEnv  # noqa: E402
from lift3dvla.evaluation import evaluate  # noqa: E402
from lift3dvla.models import LiftedPointEncoder  # noqa: E402
from lift3dvla.policies import VLAPolicy, observation_batch  # noqa: E402
from lift3dvla.training import LayerwiseVLA, SingleTaskPolicy  # noqa: E402

ENV = {"camera": "corner", "image_size": 224, "num_points": 1024, "crop_min": DEFAULT_CROP_BOX[0], "crop_max": DEFAULT_CROP_BOX[1]}


def build_policy(kind: str, task: str) -> SingleTaskPolicy | LayerwiseVLA:
    """The LightningModule (its checkpoint feeds the rollout workers) around a policy fitted to nothing:
    normalisers over [-1, 1], the observation settings of ``ENV``, ``task``."""
    dims = {"state_dim": STATE_DIM, "action_dim": ACTION_DIM}
    if kind == "mlp":
        module = SingleTaskPolicy(encoder=LiftedPointEncoder(lora_rank=2, trainable="lora"), **dims)
    else:
        args = preset_model_args("policy/vla-cpu.yaml", LayerwiseVLA, encoder=LiftedPointEncoder(trainable="none"), **dims)
        module = LayerwiseVLA(**args)
    corners = torch.tensor([[-1.0] * STATE_DIM, [1.0] * STATE_DIM]), torch.tensor([[-1.0] * ACTION_DIM, [1.0] * ACTION_DIM])
    module.policy.adopt_data(*corners, ENV, [task])
    return module.eval()


def steps_per_s(env: MetaWorldPointCloudEnv, act, steps: int) -> float:
    obs, _ = env.reset(seed=0)
    start = time.perf_counter()
    for _ in range(steps):
        obs, _, terminated, truncated, _ = env.step(act(obs))
        if terminated or truncated:
            obs, _ = env.reset()
    return steps / (time.perf_counter() - start)


@torch.no_grad()
def vla_chunk_timings(policy: VLAPolicy, obs: dict) -> dict:
    model = policy.action_model
    prefix = policy.prefix(observation_batch(obs))
    noisy, t = torch.randn(1, model.horizon, model.action_dim), torch.tensor([99])
    timings = interleaved_median_ms({"cached": lambda: model.sample(prefix, use_cache=True),
                                     "uncached": lambda: model.sample(prefix, use_cache=False),
                                     "forward": lambda: model(prefix, noisy, t)}, repeats=20)
    cached, uncached, forward = timings["cached"], timings["uncached"], timings["forward"]
    return {"prefix_tokens": prefix.shape[1], "chunk_cached_ms": cached, "chunk_uncached_ms": uncached,
            "full_forward_ms": forward, "cached_over_forward": cached / forward, "uncached_over_forward": uncached / forward}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", choices=["mlp", "vla"], default="mlp")
    parser.add_argument("--task", default="reach")
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--episodes", type=int, default=4, help="episodes per worker-count run (max 100 steps each)")
    parser.add_argument("--chunk-only", action="store_true", help="with --policy vla: only the action model's chunk timings")
    args = parser.parse_args()
    if args.chunk_only and args.policy != "vla":
        parser.error(f"--chunk-only measures the VLA's action model: it needs --policy vla, got --policy {args.policy}")
    torch.manual_seed(0)
    module = build_policy(args.policy, args.task)
    policy = module.policy
    env = MetaWorldPointCloudEnv(args.task, **ENV)
    if args.chunk_only:
        obs, _ = env.reset(seed=1)
        env.close()
        report({"task": args.task, "threads": torch.get_num_threads(), "policy": args.policy, **vla_chunk_timings(policy, obs)})
        return
    zero = np.zeros(ACTION_DIM, dtype=np.float32)
    limit = steps_per_s(env, lambda obs: zero, args.steps)
    policy.reset()
    with_policy = steps_per_s(env, policy.act, args.steps)
    obs, _ = env.reset(seed=1)

    def plan() -> None:
        policy.reset()
        policy.act(obs)

    latency = median_ms(plan, repeats=20)
    extra = vla_chunk_timings(policy, obs) if args.policy == "vla" else {}
    env.close()

    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "policy.ckpt")
        trainer = Trainer(accelerator="cpu", logger=False, enable_progress_bar=False)
        trainer.strategy.connect(module)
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
        "policy": args.policy, "policy_latency_ms": latency, **extra,
    })


if __name__ == "__main__":
    main()
