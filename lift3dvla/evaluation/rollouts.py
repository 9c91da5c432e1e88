"""Many rollouts of a policy checkpoint, in worker processes, and their summary.

Workers are started with ``spawn`` and import ``lift3dvla.envs`` (rendering set-up) before MuJoCo;
each loads the checkpoint once and keeps one env per task. A worker that dies takes its in-flight
episodes with it: they are retried once in a fresh pool, and an episode that fails again is
recorded as failed with its error, while the evaluation goes on.
"""

from __future__ import annotations

import concurrent.futures as futures
import logging
import multiprocessing as mp
import statistics
import traceback
from concurrent.futures.process import BrokenProcessPool

from tqdm.auto import tqdm

from lift3dvla.evaluation.episodes import PHASES, EpisodeResult, evaluation_seeds, run_episode
from lift3dvla.evaluation.intervals import wilson_interval

log = logging.getLogger(__name__)

_worker: dict = {}


def _init_worker(checkpoint: str, env_overrides: dict | None, own_process: bool = True) -> None:
    import torch

    import lift3dvla.envs  # noqa: F401  (rendering set-up before MuJoCo)
    from lift3dvla.evaluation.loading import load_policy

    if own_process:  # one core per worker: workers, not threads, give the parallelism
        torch.set_num_threads(1)
    _worker.update(policy=load_policy(checkpoint), envs={}, env_overrides=env_overrides or {})


def _env(task: str):
    from lift3dvla.envs import MetaWorldPointCloudEnv

    envs = _worker["envs"]
    if task not in envs:
        policy = _worker["policy"]
        kwargs = {**policy.env_kwargs(), "render_mode": "rgb_array", **_worker["env_overrides"]}
        envs[task] = MetaWorldPointCloudEnv(task, **kwargs)
    return envs[task]


def _run_job(task: str, seed: int, max_steps: int, record: bool) -> EpisodeResult:
    try:
        return run_episode(_worker["policy"], _env(task), task, seed, max_steps, record)
    except Exception:  # reported per episode: the evaluation goes on
        return EpisodeResult(task, seed, False, None, 0.0, 0, error=traceback.format_exc(limit=5))


def evaluate(
    checkpoint: str,
    tasks: list[str],
    seeds: list[int],
    episodes: int,
    workers: int = 1,
    max_steps: int = 200,
    record_first: bool = False,
    env_overrides: dict | None = None,
    progress: bool = True,
) -> list[EpisodeResult]:
    """``episodes`` rollouts per task and evaluation seed (``evaluation_seeds``), in ``workers``
    processes (0: in this process). With ``record_first`` the first episode of each task keeps its
    RGB frames."""
    if workers < 0:
        raise ValueError(f"workers must be >= 0, got {workers}")
    from lift3dvla.evaluation.loading import read_policy_checkpoint

    read_policy_checkpoint(checkpoint)  # a file the workers would refuse is refused here, once
    jobs = [
        (task, episode_seed, max_steps, record_first and s == seeds[0] and i == 0)
        for task in tasks
        for s in seeds
        for i, episode_seed in enumerate(evaluation_seeds(s, episodes))
    ]
    bar = tqdm(total=len(jobs), desc="rollouts", unit="ep", disable=not progress, leave=False)
    results: list[EpisodeResult] = []

    def done(result: EpisodeResult) -> None:
        results.append(result)
        if result.error:
            log.warning("rollout failed: task %s seed %d: %s", result.task, result.seed, result.error.strip().splitlines()[-1])
        bar.update()
        bar.set_postfix(success=f"{sum(r.success for r in results) / len(results):.2f}")

    if workers == 0:  # in this process: leave its thread count alone and close the envs afterwards
        _init_worker(checkpoint, env_overrides, own_process=False)
        try:
            for job in jobs:
                done(_run_job(*job))
        finally:
            for env in _worker["envs"].values():
                env.close()
            _worker.clear()
    else:
        _run_in_pool(jobs, checkpoint, env_overrides, workers, done)
    bar.close()
    order = {(job[0], job[1]): i for i, job in enumerate(jobs)}
    return sorted(results, key=lambda r: order[(r.task, r.seed)])


def _run_in_pool(jobs: list, checkpoint: str, env_overrides: dict | None, workers: int, done) -> None:
    pending = [(job, 0) for job in jobs]  # (job, times it was in flight when a worker died)
    while pending:
        context = mp.get_context("spawn")
        with futures.ProcessPoolExecutor(workers, mp_context=context, initializer=_init_worker, initargs=(checkpoint, env_overrides)) as pool:
            queue, pending = pending, []
            in_flight = {}
            while queue or in_flight:
                while queue and len(in_flight) < workers:
                    job, tries = queue.pop(0)
                    in_flight[pool.submit(_run_job, *job)] = (job, tries)
                finished, _ = futures.wait(in_flight, return_when=futures.FIRST_COMPLETED)
                broken = False
                for future in finished:
                    job, tries = in_flight.pop(future)
                    try:
                        done(future.result())
                    except BrokenProcessPool:
                        broken = True
                        _retry_or_fail(job, tries, pending, done)
                if broken:
                    for job, tries in in_flight.values():
                        _retry_or_fail(job, tries, pending, done)
                    pending.extend(queue)
                    break


def _retry_or_fail(job: tuple, tries: int, pending: list, done) -> None:
    task, seed = job[0], job[1]
    if tries == 0:
        pending.append((job, 1))
    else:
        done(EpisodeResult(task, seed, False, None, 0.0, 0, error="the rollout worker process died (crashed twice)"))


def summarize(results: list[EpisodeResult], seeds: list[int], episodes: int) -> dict:
    """``per_task``: success rate per evaluation seed, their mean and std; ``overall``: the mean over
    tasks (the paper's protocol: mean over seeds, then over tasks)."""
    per_task = {}
    for task in dict.fromkeys(r.task for r in results):
        rates = {}
        for s in seeds:
            members = set(evaluation_seeds(s, episodes))
            mine = [r.success for r in results if r.task == task and r.seed in members]
            rates[str(s)] = sum(mine) / len(mine) if mine else float("nan")
        values = list(rates.values())
        task_results = [r for r in results if r.task == task]
        successes, count = sum(r.success for r in task_results), len(task_results)
        per_task[task] = {
            "success_rate_per_seed": rates,
            "success_rate": statistics.fmean(values),
            "std": statistics.pstdev(values) if len(values) > 1 else 0.0,
            "successes": successes,
            "wilson_95": list(wilson_interval(successes, count)),
            "episodes": count,
            "failed_rollouts": sum(1 for r in task_results if r.error),
            # the share of rollouts that reached each stage (near the object, grasped it), where reported
            "phase_rates": {phase: sum(r.phases[phase] is not None for r in task_results) / count
                            for phase in PHASES if all(phase in r.phases for r in task_results)},
        }
    overall = statistics.fmean(t["success_rate"] for t in per_task.values()) if per_task else float("nan")
    return {"per_task": per_task, "overall": {"success_rate": overall, "tasks": len(per_task), "episodes": len(results)}}
