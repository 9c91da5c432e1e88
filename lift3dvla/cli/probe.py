"""``lift3dvla probe``: how linearly a frozen encoder's features give positions in the scene.

    lift3dvla probe --encoder runs/gcmae-cpu/version_0/checkpoints/encoder.pt \
                    --data-dir runs/data/paper13 --tasks shelf-place,hand-insert [--out probe.json]

Ridge regression from the frozen features ("pooled": CLS or PointNet's max-pool; "mean", "max",
"mean_max": over the tokens, as the policy's ``pooling`` options) to the end effector, the first object and the goal (``data/env_state``), fitted on the
training episodes and scored by R^2 per axis on the held-out ones (the DataModules' split). Prints a
table and writes (or prints) the JSON. ``--encoder fresh`` probes an unpretrained CPU lifted encoder.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from lift3dvla.parsing import OneLineArgumentParser
from lift3dvla.evaluation.probe import PROBE_TARGETS


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineArgumentParser(prog="lift3dvla probe", description="Linear probe of a frozen point encoder's features.")
    parser.add_argument("--encoder", required=True, help="encoder.pt export, GC-MAE or policy checkpoint, or 'fresh'")
    parser.add_argument("--data-dir", required=True, help="directory of demonstration stores (lift3dvla collect)")
    parser.add_argument("--tasks", required=True, help="comma list of tasks in --data-dir, or 'paper13'")
    parser.add_argument("--targets", default=",".join(PROBE_TARGETS), help=f"comma list among {', '.join(PROBE_TARGETS)} (default all)")
    parser.add_argument("--val-episodes", type=float, default=0.2, help="held-out fraction of each task's episodes (default 0.2)")
    parser.add_argument("--seed", type=int, default=0, help="episode split seed, as the DataModules' (default 0)")
    parser.add_argument("--stride", type=int, default=2, help="probe every n-th frame of an episode (default 2)")
    parser.add_argument("--max-episodes", type=int, default=None, help="first n episodes per task (default all)")
    parser.add_argument("--fresh-seed", type=int, default=0, help="weight seed of --encoder fresh (default 0)")
    parser.add_argument("--out", default=None, help="write the JSON here (default: print it)")
    return parser


def main(argv: list[str]) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    fail = parser.error
    targets = [t.strip() for t in args.targets.split(",") if t.strip()]
    if not targets or any(t not in PROBE_TARGETS for t in targets):
        fail(f"--targets must be a comma list among {', '.join(PROBE_TARGETS)}, got {args.targets!r}")
    if not 0 < args.val_episodes < 1:
        fail(f"--val-episodes must be a fraction in (0, 1), got {args.val_episodes}")
    if args.stride < 1:
        fail(f"--stride must be >= 1, got {args.stride}")
    if args.max_episodes is not None and args.max_episodes < 2:
        fail(f"--max-episodes must be >= 2 (one to fit, one to score), got {args.max_episodes}")
    out = Path(args.out) if args.out else None
    if out is not None and out.is_dir():
        fail(f"--out {out} is a directory; give a file path such as {out / 'probe.json'}")

    import torch

    from lift3dvla.data.store import DemoStore, StoreError, store_path
    from lift3dvla.envs.tasks import resolve_tasks
    from lift3dvla.evaluation.loading import load_encoder
    from lift3dvla.evaluation.probe import check_env_state, run_probe
    from lift3dvla.models import LiftedPointEncoder

    try:
        tasks = resolve_tasks(args.tasks)
    except ValueError as error:
        fail(f"--tasks: {error}")
    data_dir = Path(args.data_dir)
    if not data_dir.is_dir():
        fail(f"--data-dir {data_dir} is not a directory")
    missing = [task for task in tasks if not store_path(data_dir, task).exists()]
    if missing:
        present = sorted(p.name.removesuffix(".zarr") for p in data_dir.glob("*.zarr"))
        fail(f"--tasks: {', '.join(missing)} not in {data_dir}; it holds {', '.join(present) or 'no stores'}")
    try:
        stores = [DemoStore.open(store_path(data_dir, task)) for task in tasks]
        check_env_state(stores)
    except (StoreError, ValueError) as error:
        fail(str(error))
    try:
        if args.encoder == "fresh":
            torch.manual_seed(args.fresh_seed)
            encoder = LiftedPointEncoder().eval()
        else:
            encoder = load_encoder(args.encoder)
    except (ValueError, FileNotFoundError) as error:
        fail(f"--encoder: {error}")

    result = run_probe(encoder, stores, targets, args.val_episodes, args.seed, args.stride, args.max_episodes)
    report = {
        "encoder": args.encoder if args.encoder == "fresh" else str(Path(args.encoder).resolve()),
        "tasks": tasks,
        "targets": targets,
        "val_episodes": args.val_episodes,
        "seed": args.seed,
        "stride": args.stride,
        "frames": result.frames,
        "r2": result.r2,
        "mean": result.summary(),
    }
    print(result.table())
    text = json.dumps(report, default=lambda v: None)
    if out is None:
        print(text)
    else:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(report, indent=2, default=lambda v: None))
        print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
