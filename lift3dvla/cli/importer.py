"""``lift3dvla import``: a user's RGB-D episodes or ready-made point clouds (one HDF5 file per task) into
the demonstration store ``collect`` writes.

    lift3dvla import FILE --task NAME --out DIR --camera-convention opencv|opengl [--depth-scale 0.001]
                     [--cameras front,wrist] [--num-points 1024] [--crop-min X,Y,Z] [--crop-max X,Y,Z]
                     [--rgb] [--point-colors] [--instruction TEXT] [--repair]

Rerunning the same command resumes; the README section "Your own data" has the format and an example.
"""

from __future__ import annotations

import argparse
import logging
from dataclasses import fields

from lift3dvla.parsing import OneLineArgumentParser
from lift3dvla.cli.collect import _xyz, attach_coordinates
from lift3dvla.envs.pointcloud import DEFAULT_CROP_BOX

FORMAT = """\
input: one HDF5 file per task (h5py; robomimic / LIBERO style), every episode a group data/demo_<k>:

  data/                     attrs: instruction (or give --instruction)
    demo_0/actions          (T, A) float   action at each frame (A = 4, 7, 14, ...)
    demo_0/obs/state        (T, S) float   proprioception at each frame
  (a) RGB-D, one group per camera:
    demo_0/cameras/<name>/depth        (T, H, W) float metres, or integers with --depth-scale
    demo_0/cameras/<name>/intrinsics   (3, 3) or (T, 3, 3)
    demo_0/cameras/<name>/extrinsics   (4, 4) or (T, 4, 4) camera-to-world, rigid
    demo_0/cameras/<name>/rgb          (T, H, W, 3) uint8, optional
    every camera's depth is lifted to world points, all cameras fused, cropped, FPS to --num-points;
    depths <= 0, NaN or inf are masked (never lifted), counted and reported
  (b) ready-made world-frame clouds:
    demo_0/points/xyz       (M, 3) float   every frame's cloud, one after another
    demo_0/points/counts    (T,) int       points of each frame
    demo_0/points/rgb       (M, 3) uint8, optional
    demo_0/points/camera_to_world (4, 4), optional: the pose the lifted encoder's front face aligns with
    cropped and sampled the same way

camera conventions (--camera-convention, required for RGB-D):
  opencv   x right, y down, looking along +z; pixel (u, v) centred at (u, v) (OpenCV, ROS, RealSense)
  opengl   x right, y up, looking along -z; pixel (u, v) centred at (u + 0.5, v + 0.5) (OpenGL, MuJoCo)

Everything is checked before anything is written; rerunning the same command resumes.
Example: python scripts/import_example.py (MetaWorld renders, two cameras)."""


def _cameras(text: str) -> tuple[str, ...]:
    return tuple(name.strip() for name in text.split(","))


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineArgumentParser(
        prog="lift3dvla import",
        description="Import RGB-D episodes or ready-made point clouds from an HDF5 file into a demonstration store.",
        epilog=FORMAT,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("source", help="the HDF5 file (format below)")
    parser.add_argument("--task", required=True, help="the store's name: <out>/<task>.zarr, and the task name fit's --data.init_args.tasks takes")
    parser.add_argument("--out", required=True, help="output directory (it may hold only demonstration stores)")
    parser.add_argument("--camera-convention", choices=("opencv", "opengl"), default=None,
                        help="the file's camera frames and pixel centres (below); required for RGB-D input")
    parser.add_argument("--depth-scale", type=float, default=None, help="metres per depth unit: 0.001 for millimetres; required for integer depth")
    parser.add_argument("--cameras", type=_cameras, default=None, help="comma list of cameras to fuse, the first is primary (default: all, in name order)")
    parser.add_argument("--instruction", default=None, help="the task's language instruction (default: the file's data.attrs['instruction'])")
    parser.add_argument("--num-points", type=int, default=1024, help="points per cloud after FPS (default 1024)")
    parser.add_argument("--crop-min", type=_xyz, default=DEFAULT_CROP_BOX[0], help="crop box minimum x,y,z in world metres (default MetaWorld's)")
    parser.add_argument("--crop-max", type=_xyz, default=DEFAULT_CROP_BOX[1], help="crop box maximum x,y,z in world metres (default MetaWorld's)")
    parser.add_argument("--rgb", action="store_true", help="store the primary camera's images, resized to --image-size")
    parser.add_argument("--point-colors", action="store_true", help="store per-point RGB (needs every camera's rgb, or points/rgb)")
    parser.add_argument("--image-size", type=int, default=224, help="square size of stored images (default 224)")
    parser.add_argument("--repair", action="store_true", help="import the damaged episodes of a corrupt store again, keeping the intact ones")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar (summary only)")
    return parser


class _Bar:
    """One tqdm bar: episodes checked, then imported, of the file's; frames/s."""

    def __init__(self, enabled: bool) -> None:
        self.enabled, self._bar, self._phase = enabled, None, None

    def __call__(self, task: str, done: int, total: int, frames: int, seconds: float, phase: str) -> None:
        from tqdm import tqdm

        if phase != self._phase:
            self.close()
            self._bar = tqdm(total=total, desc=f"{task} {phase}", unit="ep", disable=not self.enabled, leave=True)
            self._phase = phase
        self._bar.n = done
        self._bar.set_postfix_str(f"{frames / seconds if seconds and frames else 0:.0f} frames/s" if phase == "importing" else "")

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


def main(argv: list[str]) -> int:
    parser = build_parser()
    args = parser.parse_args(attach_coordinates(list(argv)))
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")

    import torch

    from lift3dvla.data.collect import ConfigError
    from lift3dvla.data.importer import ImportConfig, import_episodes

    torch.set_num_threads(1)  # per-frame work is small; see collect
    try:
        config = ImportConfig(**{f.name: getattr(args, f.name) for f in fields(ImportConfig)})
    except ConfigError as error:
        parser.error(f"--{error.field.replace('_', '-')} {error.message}")
    bar = _Bar(enabled=not args.no_progress)
    try:  # a refused file, store or setting: one line from lift3dvla.cli.main's handler
        report, plan = import_episodes(config, progress=bar, repair=args.repair)
    except ConfigError as error:
        parser.error(f"--{error.field.replace('_', '-')} {error.message}")
    finally:
        bar.close()
    kind = f"RGB-D of cameras {', '.join(plan.camera_names)}" if plan.kind == "rgbd" else "ready-made clouds"
    print(f"\nimported {config.source} into {report.path}: {report.kept}/{report.requested} episodes ({kind}; "
          f"state {plan.state_dim}-D, action {plan.action_dim}-D), {report.frames} frames this run in {report.seconds:.0f} s")
    for note in report.notes:
        print(f"  {note}")
    return 0
