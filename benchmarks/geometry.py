"""Geometry and GC-MAE step speed on CPU: FPS (cloud by cloud, against the batched torch loop of the
accelerators), kNN, per-group Chamfer vs one naive Chamfer, the training step.

``training_step_ms``: forward + backward of the CPU preset's GC-MAE on a grouped batch, as the fit loop
runs it; ``grouping_ms``: FPS + kNN of both frames (``GCMAEModel.group``), which the DataLoader workers
run beside the step; ``tokenizer_ms``: the group embedding's forward + backward, the tokenizer's part of
the step. Shares are against the training step in the same run (noisy machines): ``tokenizer_share``
(aim <= 0.10), ``grouping_share_if_in_step`` (what the step would pay without the workers),
``chamfer_share``.
Usage: python benchmarks/geometry.py [--batch 32] [--repeats 10]
"""

from __future__ import annotations

import argparse
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(__file__))
from common import median_ms, report  # noqa: E402

from lift3dvla.geometry import chamfer_l2, farthest_point_sample, gather_points, knn_group  # noqa: E402
from lift3dvla.geometry.sampling import farthest_point_sample_loop  # noqa: E402
from lift3dvla.models import DEFAULT_WORKSPACE  # noqa: E402
from lift3dvla.training import GCMAE  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--points", type=int, default=1024)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--mask-ratio", type=float, default=0.6)
    args = parser.parse_args()
    torch.manual_seed(0)
    lo, hi = (torch.tensor(v) for v in DEFAULT_WORKSPACE)
    points = lo + torch.rand(args.batch, args.points, 3) * (hi - lo)
    camera = torch.eye(4).expand(args.batch, 4, 4)

    model = GCMAE().model  # the CPU preset's GC-MAE, as benchmarks/train.py
    encoder = model.encoder
    groups, k = encoder.tokenizer.num_groups, encoder.tokenizer.group_size
    centers = gather_points(points, farthest_point_sample(points, groups))
    next_points = points + 0.005 * torch.randn_like(points)
    frames = model.group(points, next_points)  # what the DataLoader workers hand the step

    def training_step() -> None:  # the fit loop's step on its grouped batch
        model.zero_grad(set_to_none=True)
        model.forward_grouped(frames, camera).loss.backward()

    def tokenizer_step() -> None:  # the tokenizer's part of that step: the group embedding
        model.zero_grad(set_to_none=True)
        encoder.tokenizer.embed(frames.neighborhoods, frames.centers).square().mean().backward()

    # Chamfer over the masked groups of the batch, with a prediction that needs gradients.
    num_masked = round(args.mask_ratio * groups)
    neighborhoods, _ = knn_group(points, centers, k)
    target = neighborhoods[:, :num_masked].reshape(-1, k, 3)
    pred = (target + 0.01 * torch.randn_like(target)).requires_grad_(True)

    def chamfer_group() -> None:
        chamfer_l2(pred, target).backward()

    def chamfer_naive() -> None:  # one Chamfer over all masked points of each sample: a different loss
        chamfer_l2(pred.reshape(args.batch, -1, 3), target.reshape(args.batch, -1, 3)).backward()

    r = args.repeats
    result = {
        "batch": args.batch,
        "threads": torch.get_num_threads(),
        "fps_ms": median_ms(lambda: farthest_point_sample(points, groups), r),
        "fps_torch_loop_ms": median_ms(lambda: farthest_point_sample_loop(points, groups, torch.zeros(args.batch, dtype=torch.long)), r),
        "knn_ms": median_ms(lambda: knn_group(points, centers, k), r),
        "chamfer_group_ms": median_ms(chamfer_group, r),
        "chamfer_naive_ms": median_ms(chamfer_naive, max(2, r // 5), warmup=1),
        "grouping_ms": median_ms(lambda: model.group(points, next_points), r),
        "tokenizer_ms": median_ms(tokenizer_step, r),
        "training_step_ms": median_ms(training_step, r),
    }
    result["tokenizer_share"] = result["tokenizer_ms"] / result["training_step_ms"]
    result["grouping_share_if_in_step"] = result["grouping_ms"] / result["training_step_ms"]
    result["chamfer_share"] = result["chamfer_group_ms"] / result["training_step_ms"]
    report(result)


if __name__ == "__main__":
    main()
