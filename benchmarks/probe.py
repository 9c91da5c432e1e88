"""Representation benchmark: linear-probe R^2 of positions from frozen encoder features, held-out episodes.

    python benchmarks/probe.py [--data DIR] [--tasks shelf-place,hand-insert] [--gcmae ENCODER.pt]

Rows, all measured in this run on the same frames: ``gcmae`` (the CPU GC-MAE encoder of
configs/gcmae/cpu.yaml, the mean of its tokens, what GC-MAE trains), ``gcmae_cls`` (its CLS token),
``fresh`` (the same architecture unpretrained, mean of tokens) and ``pointnet`` (the max-pooled
feature of a PointNet trained by configs/policy/mlp-cpu.yaml on each task, probed on that task).
Each value is the R^2 of the end effector (hand), the first object and the goal, mean over x, y, z
and tasks (axes that barely vary are left out). Missing encoders are trained first by
scripts/results_representation.sh (resumable; about an hour on 2 cores from nothing). The aim:
gcmae >= pointnet on every target, and gcmae >= fresh + 0.1 on object and goal.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(__file__))
from common import report  # noqa: E402

from lift3dvla.data.store import DemoStore, store_path  # noqa: E402
from lift3dvla.evaluation import load_encoder  # noqa: E402
from lift3dvla.evaluation.probe import PROBE_TARGETS, run_probe  # noqa: E402
from lift3dvla.models import LiftedPointEncoder  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="runs/data/paper13")
    parser.add_argument("--tasks", default="shelf-place,hand-insert")
    parser.add_argument("--gcmae", default="runs/gcmae-cpu/paper13/checkpoints/encoder.pt")
    parser.add_argument("--pointnet", default="runs/policy-mlp-cpu/pointnet-{task}/checkpoints/last.ckpt",
                        help="PointNet policy checkpoint per task ({task} is replaced)")
    args = parser.parse_args()
    os.chdir(ROOT)
    tasks = args.tasks.split(",")
    needed = [Path(args.gcmae), *(Path(args.pointnet.format(task=t)) for t in tasks)]
    if not all(p.is_file() for p in needed):
        print("training the missing encoders with scripts/results_representation.sh", flush=True)
        env = {**os.environ, "DATA_DIR": args.data, "PROBE_TASKS": args.tasks, "SETS": "lora"}
        subprocess.run(["bash", "scripts/results_representation.sh"], check=True, env=env)

    start = time.time()
    stores = [DemoStore.open(store_path(args.data, task)) for task in tasks]
    torch.manual_seed(0)  # the fresh encoder of scripts/results_representation.sh (weights seed 0)
    fresh = LiftedPointEncoder().eval()
    lifted = {"gcmae": load_encoder(args.gcmae), "fresh": fresh}
    rows = {}
    for name, encoder in lifted.items():
        summary = run_probe(encoder, stores).summary()
        rows[name] = summary["mean"]
        if name == "gcmae":
            rows["gcmae_cls"] = summary["pooled"]
    per_task = [run_probe(load_encoder(args.pointnet.format(task=s.task)), [s]).summary()["pooled"] for s in stores]
    rows["pointnet"] = {t: float(np.nanmean([p[t] for p in per_task])) for t in PROBE_TARGETS}
    gcmae, fresh, pointnet = rows["gcmae"], rows["fresh"], rows["pointnet"]
    report({
        "r2": {row: {t: round(v, 4) for t, v in values.items()} for row, values in rows.items()},
        "tasks": tasks,
        "aim_met": {
            "above_pointnet": all(gcmae[t] >= pointnet[t] for t in PROBE_TARGETS),
            "above_fresh_plus_0.1": all(gcmae[t] >= fresh[t] + 0.1 for t in ("object", "goal")),
        },
        "seconds": time.time() - start,
    })


if __name__ == "__main__":
    main()
