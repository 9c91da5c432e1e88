"""Collection throughput against the renderer's own limit, and two-worker scaling.

Prints one JSON line (last line of output):
  frames_per_s               one worker collecting drawer-open demonstrations: point clouds (1024
                             points) with RGB, scripted policy, store writes included
  render_limit_frames_per_s  bare renders (RGB + depth, one pass, same camera and size) in a worker of
                             the same run: no simulation, no points, no storage
  ratio                      frames_per_s / render_limit_frames_per_s (aim >= 0.7)
  workers2_speedup           two workers collecting at once (summed rates) over one (aim >= 1.6)
  stock_renderer_frames_per_s  mujoco.Renderer's separate RGB and depth passes (multisampled, same
                             plain scene), for reference: what the per-frame path started from
Every measurement runs in a spawned worker process set up as the CLI's workers are.

    .venv/bin/python benchmarks/collect.py [--task drawer-open] [--episodes 6]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import tempfile
import time
from pathlib import Path

import lift3dvla.envs  # noqa: F401  (rendering set-up before MuJoCo loads)
from lift3dvla.data.collect import CollectConfig, collect_task
from lift3dvla.data.workers import init_worker


def render_rates(task: str, frames: int) -> dict[str, float]:
    """Frames/s of our one-pass RGB + depth render and of mujoco.Renderer's two passes, no processing."""
    import mujoco

    from lift3dvla.envs import MetaWorldPointCloudEnv

    env = MetaWorldPointCloudEnv(task, rgb=True)
    env.reset(seed=0)
    data, camera = env.metaworld_env.data, env.camera

    def rate(render) -> float:
        render()
        start = time.perf_counter()
        for _ in range(frames):
            render()
        return frames / (time.perf_counter() - start)

    ours = rate(lambda: camera.render_images(data, rgb=True))
    stock = mujoco.Renderer(env.metaworld_env.model, 224, 224)
    for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION, mujoco.mjtRndFlag.mjRND_SKYBOX):
        stock.scene.flags[flag] = 0

    def stock_render() -> None:
        stock.update_scene(data, camera=camera.cam_id)
        stock.render()
        stock.enable_depth_rendering()
        stock.update_scene(data, camera=camera.cam_id)
        stock.render()
        stock.disable_depth_rendering()

    reference = rate(stock_render)
    stock.close()
    env.close()
    return {"render_limit": ours, "stock": reference}


def collection_rate(task: str, episodes: int, out: str) -> float:
    """Frames/s of one worker's collection loop (episodes recorded and written)."""
    report = collect_task(CollectConfig(tasks=(task,), episodes=episodes, out=out, rgb=True, num_points=1024), task)
    return report.frames / report.seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="drawer-open")
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--render-frames", type=int, default=300)
    args = parser.parse_args()
    context = mp.get_context("spawn")
    with tempfile.TemporaryDirectory() as tmp:
        outs = [str(Path(tmp, name)) for name in ("one", "two_a", "two_b")]
        pool = context.Pool(1, initializer=init_worker)
        renders = pool.apply(render_rates, (args.task, args.render_frames))
        one = pool.apply(collection_rate, (args.task, args.episodes, outs[0]))
        pool.close()
        pool.join()
        pool = context.Pool(2, initializer=init_worker)
        two = pool.starmap(collection_rate, [(args.task, args.episodes, out) for out in outs[1:]])
        pool.close()
        pool.join()
    result = {
        "frames_per_s": round(one, 1),
        "render_limit_frames_per_s": round(renders["render_limit"], 1),
        "ratio": round(one / renders["render_limit"], 3),
        "workers2_speedup": round(sum(two) / one, 3),
        "stock_renderer_frames_per_s": round(renders["stock"], 1),
        "task": args.task,
        "episodes": args.episodes,
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
