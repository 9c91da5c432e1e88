"""The worked example of README "Your own data": a small RGB-D dataset in the import format, written
from MetaWorld renders with two cameras (real images with known geometry), then imported.

    .venv/bin/python scripts/import_example.py [--out runs/import-example] [--task button-press]
        [--episodes 2] [--image-size 224] [--num-points 1024] [--convention opencv] [--millimetres]

Writes ``<out>/<task>.hdf5`` (every camera's depth, intrinsics, extrinsics and RGB, the states, actions
and instruction of scripted demonstrations) and imports it with ``lift3dvla import`` into
``<out>/data/<task>.zarr``; then prints the commands that pretrain and fine-tune on it. Episode
``demo_<s>`` is the demonstration from reset seed s, so the store holds the episodes
``lift3dvla collect --camera corner,corner2`` records with the same seeds (tests/test_import.py checks
their clouds agree). Rerunning resumes the import.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import lift3dvla.envs  # noqa: E402,F401  (rendering set-up before MuJoCo loads)

CAMERAS = ("corner", "corner2")
# MuJoCo (OpenGL) camera frame -> OpenCV's: y and z flipped (the inverse of the importer's conversion).
_FLIP = np.diag([1.0, -1.0, -1.0, 1.0])

log = logging.getLogger("import_example")


def to_convention(intrinsics: np.ndarray, camera_to_world: np.ndarray, convention: str) -> tuple[np.ndarray, np.ndarray]:
    """A MuJoCo camera's K (3, 3) and pose (4, 4) as a file in ``convention`` holds them: OpenCV's
    camera frame looks along +z with y down, and its pixel centres sit half a pixel earlier."""
    if convention == "opengl":
        return intrinsics, camera_to_world
    k = np.array(intrinsics, dtype=np.float64)
    k[0, 2] -= 0.5
    k[1, 2] -= 0.5
    return k, camera_to_world @ _FLIP


def write_example(
    path: str | Path,
    task: str = "button-press",
    episodes: int = 2,
    seed: int = 0,
    image_size: int = 224,
    convention: str = "opencv",
    millimetres: bool = False,
    cameras: tuple[str, ...] = CAMERAS,
    success_hold: int = 5,
    max_attempts: int = 20,
) -> list[int]:
    """Write ``episodes`` successful scripted demonstrations of ``task`` (seeds from ``seed`` on, failed
    ones skipped, as ``collect`` does) to the HDF5 file ``path``. Returns the seeds written."""
    import h5py

    from lift3dvla.envs import MetaWorldPointCloudEnv, instruction
    from lift3dvla.envs.scripted import record_demonstration, scripted_policy

    env = MetaWorldPointCloudEnv(task, camera=",".join(cameras), image_size=image_size, num_points=64)
    policy, seeds = scripted_policy(task), []
    try:
        with h5py.File(path, "w") as file:
            data = file.create_group("data")
            data.attrs["instruction"] = instruction(task)
            for attempt in range(seed, seed + max_attempts):
                if len(seeds) == episodes:
                    break
                views: list = []  # per frame: one CameraFrame per camera
                demo = record_demonstration(env, policy, seed=attempt, success_hold=success_hold,
                                            on_frame=lambda e: views.append(e.render_views(rgb=True)))
                if not demo.success:
                    continue
                group = data.create_group(f"demo_{attempt}")
                group["actions"] = demo.frames["action"]
                group["obs/state"] = demo.frames["state"]
                for index, name in enumerate(cameras):
                    frames = [frame[index] for frame in views]
                    k, pose = to_convention(frames[0].intrinsics, frames[0].camera_to_world, convention)
                    depth = np.stack([frame.depth for frame in frames])  # T H W metres
                    camera = group.create_group(f"cameras/{name}")
                    if millimetres:
                        camera.create_dataset("depth", data=np.round(depth * 1000).astype(np.uint16), compression="gzip")
                    else:
                        camera.create_dataset("depth", data=depth, compression="gzip")
                    camera["intrinsics"] = k  # 3x3: the same at every frame
                    camera["extrinsics"] = pose  # 4x4 camera-to-world: MetaWorld's cameras are fixed
                    camera.create_dataset("rgb", data=np.stack([frame.rgb for frame in frames]), compression="gzip")
                seeds.append(attempt)
                log.info("wrote demo_%d: %d frames", attempt, demo.length)
    finally:
        env.close()
    if len(seeds) < episodes:
        raise RuntimeError(f"only {len(seeds)} of {episodes} {task} demonstrations succeeded in seeds {seed}..{seed + max_attempts - 1}")
    return seeds


def import_command(path: Path, task: str, out: Path, num_points: int, image_size: int, convention: str, millimetres: bool) -> list[str]:
    """The ``lift3dvla import`` arguments for the example file."""
    argv = ["import", str(path), "--task", task, "--out", str(out), "--camera-convention", convention,
            "--cameras", ",".join(CAMERAS), "--num-points", str(num_points), "--image-size", str(image_size), "--rgb"]
    return argv + (["--depth-scale", "0.001"] if millimetres else [])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="runs/import-example", help="folder for the HDF5 file and the store (data/)")
    parser.add_argument("--task", default="button-press", help="MetaWorld task of the demonstrations")
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--image-size", type=int, default=224)
    parser.add_argument("--num-points", type=int, default=1024)
    parser.add_argument("--convention", choices=("opencv", "opengl"), default="opencv", help="camera convention the file is written in")
    parser.add_argument("--millimetres", action="store_true", help="write depth as uint16 millimetres (imported with --depth-scale 0.001)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")

    from lift3dvla.cli import main as lift3dvla

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{args.task}.hdf5"
    if not path.exists():  # written whole or rewritten: a half-written file is replaced below
        partial = path.with_suffix(".hdf5.writing")
        write_example(partial, args.task, args.episodes, image_size=args.image_size, convention=args.convention, millimetres=args.millimetres)
        partial.replace(path)
    log.info("RGB-D episodes: %s", path)
    code = lift3dvla(import_command(path, args.task, out / "data", args.num_points, args.image_size, args.convention, args.millimetres))
    if code == 0:
        print(f"""
next: pretrain and fine-tune on the imported store ({out / 'data'}):
  lift3dvla fit -c configs/gcmae/cpu.yaml --data.init_args.data_dir {out / 'data'} --data.init_args.tasks {args.task} --data.init_args.num_points {args.num_points}
  lift3dvla fit -c configs/policy/mlp-cpu.yaml -c configs/policy/val-curves.yaml --data.init_args.data_dir {out / 'data'} --data.init_args.tasks {args.task} --data.init_args.num_points {args.num_points} \\
    --model.init_args.encoder_path runs/gcmae-cpu/version_0/checkpoints/encoder.pt""")
    return code


if __name__ == "__main__":
    sys.exit(main())
