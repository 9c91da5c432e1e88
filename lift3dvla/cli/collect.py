"""``lift3dvla collect``: record scripted MetaWorld demonstrations with point clouds into zarr stores.

    lift3dvla collect --tasks button-press,reach --episodes 100 --out data/metaworld [--workers N]
                      [--seed S] [--rgb/--no-rgb] [--point-colors] [--camera corner] [--image-size 224]
                      [--num-points 1024] [--crop-min X,Y,Z] [--crop-max X,Y,Z] [--repair]

Rerunning the same command resumes; the README section "MetaWorld demonstrations" has the store layout.
"""

from __future__ import annotations

import argparse
import logging
import sys
from dataclasses import fields

from lift3dvla.parsing import OneLineArgumentParser
from lift3dvla.envs.pointcloud import DEFAULT_CROP_BOX
from lift3dvla.envs.tasks import resolve_tasks


def _xyz(text: str) -> tuple[float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3:
        raise argparse.ArgumentTypeError(f"expected three comma-separated numbers x,y,z, got {text!r}")
    return values


def _tasks(text: str) -> list[str]:
    try:
        return resolve_tasks(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from error


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineArgumentParser(prog="lift3dvla collect", description="Record MetaWorld scripted demonstrations with point clouds.")
    parser.add_argument("--tasks", type=_tasks, required=True, help="comma list of MetaWorld v3 tasks, 'paper13' or 'all'")
    parser.add_argument("--episodes", type=int, required=True, help="kept episodes per task (>= 1)")
    parser.add_argument("--out", required=True, help="output directory: one <task>.zarr store per task")
    parser.add_argument("--workers", type=int, default=1, help="processes, each collecting whole tasks (default 1)")
    parser.add_argument("--seed", type=int, default=0, help="first demonstration seed; attempt k uses seed+k (default 0)")
    parser.add_argument("--rgb", action=argparse.BooleanOptionalAction, default=True, help="store 224x224 camera images (default on)")
    parser.add_argument("--point-colors", action="store_true", help="store per-point RGB alongside the clouds")
    parser.add_argument("--camera", default="corner", help="MetaWorld camera, or a comma list fused into one cloud; the first is the primary (default corner)")
    parser.add_argument("--image-size", type=int, default=224, help="square image size in pixels (default 224)")
    parser.add_argument("--num-points", type=int, default=1024, help="points per cloud after FPS (default 1024)")
    parser.add_argument("--crop-min", type=_xyz, default=DEFAULT_CROP_BOX[0], help="crop box minimum x,y,z in world metres")
    parser.add_argument("--crop-max", type=_xyz, default=DEFAULT_CROP_BOX[1], help="crop box maximum x,y,z in world metres")
    parser.add_argument("--max-steps", type=int, default=200, help="episode length limit (default 200)")
    parser.add_argument("--success-hold", type=int, default=5, help="steps success must hold to keep an episode (default 5)")
    parser.add_argument("--attempts-per-episode", type=float, default=5.0, help="retry limit: attempts per requested episode (default 5)")
    parser.add_argument("--repair", action="store_true", help="record the damaged episodes of corrupt stores again from their seeds, keeping the intact ones")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars (summary only)")
    return parser


class _Bars:
    """One tqdm bar per task: kept episodes of the requested count, frames/s, kept / rejected."""

    def __init__(self, tasks: list[str], episodes: int, enabled: bool) -> None:
        from tqdm import tqdm

        width = max(map(len, tasks))
        self._bars = {
            task: tqdm(total=episodes, desc=task.ljust(width), position=i, unit="ep", disable=not enabled, leave=True)
            for i, task in enumerate(tasks)
        }

    def __call__(self, task: str, kept: int, rejected: int, frames: int, seconds: float) -> None:
        bar = self._bars[task]
        bar.n = kept
        bar.set_postfix_str(f"kept={kept} rejected={rejected} {frames / seconds if seconds else 0:.0f} frames/s")

    def close(self) -> None:
        for bar in self._bars.values():
            bar.close()


def attach_coordinates(argv: list[str], flags: tuple[str, ...] = ("--crop-min", "--crop-max")) -> list[str]:
    """``--crop-min -0.5,0.2,0.005`` -> ``--crop-min=-0.5,0.2,0.005``: argparse reads a value that
    starts with "-" (and is not one plain number) as a flag."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        if argv[i] in flags and i + 1 < len(argv) and argv[i + 1][:1] == "-" and argv[i + 1][1:2] in "0123456789.":
            out.append(f"{argv[i]}={argv[i + 1]}")
            i += 2
        else:
            out.append(argv[i])
            i += 1
    return out


def main(argv: list[str]) -> int:
    parser = build_parser()
    args = parser.parse_args(attach_coordinates(list(argv)))
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")

    import torch

    from lift3dvla.data.collect import CollectConfig, ConfigError, collect

    # The per-frame tensors are small: extra intra-op threads only contend with the renderer's.
    torch.set_num_threads(1)

    try:
        # The flags are named after the config's fields.
        config = CollectConfig(**{f.name: getattr(args, f.name) for f in fields(CollectConfig)})
    except ConfigError as error:
        parser.error(f"--{error.field.replace('_', '-')} {error.message}")  # exits with status 2
    bars = _Bars(list(config.tasks), config.episodes, enabled=not args.no_progress)
    try:  # a refused store or setting: one line from lift3dvla.cli.main's handler
        reports = collect(config, progress=bars, repair=args.repair)
    finally:
        bars.close()
    print(f"\ncollected into {config.out}:")
    for r in reports:
        run = f"{r.frames} frames in {r.seconds:.0f} s ({r.frames / r.seconds:.0f} frames/s)" if r.frames else "nothing new to record"
        print(f"  {r.task:<28} {r.kept}/{r.requested} episodes, {r.rejected} rejected of {r.attempts} attempts, {run}")
        if not r.short_by:  # a short task's notes go to stderr below
            for note in r.notes:
                print(f"  {'':<28} {note}")
    short = [r for r in reports if r.short_by]
    for r in short:
        print(f"  SHORT: {r.task} has {r.kept} of {r.requested} episodes ({r.short_by} missing); {'; '.join(r.notes)}", file=sys.stderr)
    return 1 if short else 0
