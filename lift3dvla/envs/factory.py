"""Wrapped and vectorised point-cloud envs, shaped the way ``metaworld.evaluation.evaluation`` drives them.

The harness reads ``infos["final_info"]["episode"]["r"]`` (RecordEpisodeStatistics, same-step
autoreset) and calls ``task_name`` / ``toggle_terminate_on_success`` on each sub-env, as MetaWorld's
own ``make_mt_envs`` sets up.
"""

from __future__ import annotations

from functools import partial
from typing import Any, Literal

import gymnasium as gym

from lift3dvla.envs.metaworld_env import MetaWorldPointCloudEnv


def make_env(task: str, **env_kwargs: Any) -> gym.Env:
    """One MetaWorldPointCloudEnv with episode statistics (``info["episode"]`` at episode ends)."""
    return gym.wrappers.RecordEpisodeStatistics(MetaWorldPointCloudEnv(task, **env_kwargs))


def make_vector_env(
    tasks: list[str],
    envs_per_task: int = 1,
    vectorization: Literal["sync", "async"] = "sync",
    **env_kwargs: Any,
) -> gym.vector.VectorEnv:
    """``envs_per_task`` copies of each task in one vector env (same-step autoreset).

    "async" runs each env in its own process, started with ``spawn``: the child imports
    ``lift3dvla.envs`` (rendering set-up) before MuJoCo, and never inherits a GL context.
    """
    if envs_per_task < 1:
        raise ValueError(f"envs_per_task must be >= 1, got {envs_per_task}")
    env_fns = [partial(make_env, task, **env_kwargs) for task in tasks for _ in range(envs_per_task)]
    mode = gym.vector.AutoresetMode.SAME_STEP
    if vectorization == "sync":
        return gym.vector.SyncVectorEnv(env_fns, autoreset_mode=mode)
    if vectorization == "async":
        return gym.vector.AsyncVectorEnv(env_fns, context="spawn", autoreset_mode=mode)
    raise ValueError(f"vectorization must be 'sync' or 'async', got {vectorization!r}")
