"""How far a policy's actions move when a held-out frame's cloud is the same scene sampled another way.

    python scripts/results_order_sensitivity.py runs/policy-mlp-cpu/table-*-shelf-place --task shelf-place

For each policy (a run directory's ``checkpoints/last.ckpt``, or a checkpoint file) and each validation
frame of ``--task`` (the DataModule's split: ``--val-episodes``, ``--seed``, as the fits'), the
normalised action on the frame as stored is compared with the action on (1) the same points in a
random order (the lifted encoder's FPS starts at the first point, so it picks other centres and groups)
and (2) 10% of the points replaced by repeats of the others (another sample of the same surfaces).
In closed loop every frame is a fresh sample of the scene, so an encoder whose actions move under
these moves its actions between frames for no reason. Prints one markdown row per policy, the mean
squared change beside the validation error (all in normalised action units), and the same as one
JSON line last.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from lift3dvla.data import ActionChunkDataModule
from lift3dvla.evaluation import load_policy, run_checkpoint


def resampled(points: torch.Tensor, generator: torch.Generator, keep: float) -> torch.Tensor:
    """(B, N, 3) -> each cloud's points in a random order, the last (1 - keep) of them repeats of the rest."""
    b, n, _ = points.shape
    order = torch.rand(b, n, generator=generator).argsort(dim=1)
    kept = int(round(keep * n))
    if kept < n:
        repeats = order[:, torch.randint(0, kept, (n - kept,), generator=generator)]
        order = torch.cat([order[:, :kept], repeats], dim=1)
    return points.gather(1, order[..., None].expand(-1, -1, 3))


@torch.no_grad()
def sensitivity(policy, datamodule: ActionChunkDataModule, seed: int) -> dict:
    generator = torch.Generator().manual_seed(seed)
    sums, frames = {"val_mse": 0.0, "reorder_mse": 0.0, "resample10_mse": 0.0}, 0
    for batch in datamodule.val_dataloader():
        target = policy.action_normalizer(batch["action"][:, : policy.horizon].float())
        stored = policy.head(policy.features(batch))
        reordered = policy.head(policy.features({**batch, "point_cloud": resampled(batch["point_cloud"], generator, 1.0)}))
        resample = policy.head(policy.features({**batch, "point_cloud": resampled(batch["point_cloud"], generator, 0.9)}))
        for key, other in (("val_mse", target), ("reorder_mse", reordered), ("resample10_mse", resample)):
            sums[key] += (stored - other).square().flatten(1).mean(1).sum().item()
        frames += len(target)
    return {key: value / frames for key, value in sums.items()} | {"frames": frames}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("policies", nargs="+", type=Path, help="run directories (checkpoints/last.ckpt) or checkpoint files")
    parser.add_argument("--task", required=True)
    parser.add_argument("--data-dir", default="runs/data/paper13")
    parser.add_argument("--val-episodes", type=float, default=0.1, help="as the fits' DataModule (the CPU presets: 0.1)")
    parser.add_argument("--seed", type=int, default=0, help="the episode split's seed, as the fits'; also the draws'")
    args = parser.parse_args()
    checkpoints = [run_checkpoint(p) for p in args.policies]
    missing = [str(p) for p in checkpoints if not p.is_file()]
    if missing:
        parser.error(f"policies: no checkpoint at {', '.join(missing)}")
    torch.set_num_threads(1)
    policies = [load_policy(checkpoint) for checkpoint in checkpoints]
    datamodule = ActionChunkDataModule(args.data_dir, args.task, batch_size=64, horizon=max(p.horizon for p in policies),
                                       val_episodes=args.val_episodes, seed=args.seed)
    datamodule.setup("fit")
    results = {}
    print("| policy | val_mse | reorder_mse | resample10_mse | reorder / val |\n|---|---|---|---|---|")
    for path, policy in zip(args.policies, policies):
        name = path.name if path.is_dir() else str(path)
        r = results[name] = sensitivity(policy, datamodule, args.seed)
        print(f"| {name} | {r['val_mse']:.4f} | {r['reorder_mse']:.4f} | {r['resample10_mse']:.4f} | {r['reorder_mse'] / r['val_mse']:.2f} |", flush=True)
    print(json.dumps({"task": args.task, "frames": next(iter(results.values()))["frames"],
                      "policies": {k: {m: round(v, 5) for m, v in r.items() if m != "frames"} for k, r in results.items()}}))


if __name__ == "__main__":
    main()
