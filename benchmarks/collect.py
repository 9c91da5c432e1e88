"""Collection throughput against the renderer's own limit, and two-worker scaling.

Prints one JSON line (last line of output):
  frames_per_s               one worker collecting drawer-open demonstrations: point clouds (1024
                             points) with RGB, scripted policy, store writes included
  render_limit_frames_per_s  bare renders (RGB + depth, one pass, same camera and size) in the same
                             worker: no simulation, no points, no storage
  ratio                      frames_per_s / render_limit_frames_per_s (aim >= 0.7); both are measured
                             in ``--rounds`` alternating bursts (a burst of renders, then ``--episodes``
                             collected), each rate over all its bursts, so a change of load hits both
  workers2_speedup           two workers collecting at once (summed rates) over one (aim >= 1.6)
  stock_renderer_frames_per_s  mujoco.Renderer's separate RGB and depth passes (multisampled, same
                             plain scene), for reference: what the per-frame path started from
Every measurement runs in a spawned worker process set up as the CLI's workers are.

    .venv/bin/python benchmarks/collect.py [--task drawer-open] [--episodes 2] [--rounds 4]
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


def timed(render, frames: int) -> tuple[int, float]:
    """(frames, seconds) of ``frames`` calls of ``render`` after one untimed call."""
    render()
    start = time.perf_counter()
    for _ in range(frames):
        render()
    return frames, time.perf_counter() - start


def stock_rate(env, frames: int) -> float:
    """Frames/s of mujoco.Renderer's separate RGB and depth passes (plain scene), no processing."""
    import mujoco

    stock = mujoco.Renderer(env.metaworld_env.model, 224, 224)
    for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION, mujoco.mjtRndFlag.mjRND_SKYBOX):
        stock.scene.flags[flag] = 0
    data, cam_id = env.metaworld_env.data, env.camera.cam_id

    def render() -> None:
        stock.update_scene(data, camera=cam_id)
        stock.render()
        stock.enable_depth_rendering()
        stock.update_scene(data, camera=cam_id)
        stock.render()
        stock.disable_depth_rendering()

    count, seconds = timed(render, frames)
    stock.close()
    return count / seconds


def collection_run(task: str, episodes: int, out: str) -> tuple[int, float]:
    """(frames, seconds) of one worker's collection loop (episodes recorded and written)."""
    report = collect_task(CollectConfig(tasks=(task,), episodes=episodes, out=out, rgb=True, num_points=1024), task)
    return report.frames, report.seconds


def interleaved_rates(task: str, rounds: int, episodes: int, render_frames: int, out: str) -> dict[str, float]:
    """Collection and bare-render rates of one worker, measured in alternating bursts."""
    from lift3dvla.envs import MetaWorldPointCloudEnv

    env = MetaWorldPointCloudEnv(task, rgb=True)
    env.reset(seed=0)
    totals = {"render": [0, 0.0], "collect": [0, 0.0]}
    try:
        for round_index in range(rounds):
            for key, (frames, seconds) in (
                ("render", timed(lambda: env.camera.render_images(env.metaworld_env.data, rgb=True), render_frames)),
                ("collect", collection_run(task, episodes, str(Path(out, f"round{round_index}")))),
            ):
                totals[key][0] += frames
                totals[key][1] += seconds
        stock = stock_rate(env, render_frames // 2)
    finally:
        env.close()
    return {key: frames / seconds for key, (frames, seconds) in totals.items()} | {"stock": stock}


def collection_rate(task: str, episodes: int, out: str) -> float:
    frames, seconds = collection_run(task, episodes, out)
    return frames / seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="drawer-open")
    parser.add_argument("--episodes", type=int, default=2, help="episodes collected per round")
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--render-frames", type=int, default=150, help="bare renders per round")
    args = parser.parse_args()
    context = mp.get_context("spawn")
    with tempfile.TemporaryDirectory() as tmp:
        pool = context.Pool(1, initializer=init_worker)
        rates = pool.apply(interleaved_rates, (args.task, args.rounds, args.episodes, args.render_frames, str(Path(tmp, "one"))))
        pool.close()
        pool.join()
        # Two workers against one, each collecting the episodes of all rounds.
        episodes = args.episodes * args.rounds
        pool = context.Pool(2, initializer=init_worker)
        two = pool.starmap(collection_rate, [(args.task, episodes, str(Path(tmp, name))) for name in ("two_a", "two_b")])
        pool.close()
        pool.join()
        pool = context.Pool(1, initializer=init_worker)
        one = pool.apply(collection_rate, (args.task, episodes, str(Path(tmp, "one_again"))))
        pool.close()
        pool.join()
    result = {
        "frames_per_s": round(rates["collect"], 1),
        "render_limit_frames_per_s": round(rates["render"], 1),
        "ratio": round(rates["collect"] / rates["render"], 3),
        "workers2_speedup": round(sum(two) / one, 3),
        "stock_renderer_frames_per_s": round(rates["stock"], 1),
        "task": args.task,
        "episodes": args.episodes * args.rounds,
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
