"""Demonstrations from MetaWorld's scripted policies, recorded with point-cloud observations.

An episode is kept when the policy succeeds and success then holds for ``success_hold`` consecutive
steps (the anchors' rule, METHOD.md "Evaluation protocols"). Recording stops at the end of that run:
an episode holds frames 0 .. success_step + success_hold - 1, so demonstrations do not end in long
idle tails. Frame t pairs observation o_t with the action a_t taken from it.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Callable

import numpy as np
from metaworld.policies import ENV_POLICY_MAP
from metaworld.policies.policy import Policy

from lift3dvla.envs.metaworld_env import MetaWorldPointCloudEnv
from lift3dvla.envs.tasks import metaworld_name

# Observation keys recorded per frame (those the env produces), besides action and crop_count.
_RECORDED = ("point_cloud", "point_rgb", "rgb", "state")


@dataclass
class Demonstration:
    """One recorded episode. frames: name -> (T, ...) arrays (point_cloud, state, action, crop_count,
    env_state (MetaWorld's full 39-D observation), and rgb / point_rgb when the env makes them); success_step: first frame of the final success run,
    or -1 when the episode failed."""

    frames: dict[str, np.ndarray]
    seed: int
    success: bool
    success_step: int

    @property
    def length(self) -> int:
        return len(self.frames["action"])


def scripted_policy(task: str) -> Policy:
    """MetaWorld's hand-written policy for a task."""
    return ENV_POLICY_MAP[metaworld_name(task)]()


def record_demonstration(
    env: MetaWorldPointCloudEnv,
    policy: Policy,
    seed: int,
    success_hold: int = 5,
    on_frame: Callable[[MetaWorldPointCloudEnv], None] | None = None,
) -> Demonstration:
    """Roll the scripted policy out from ``env.reset(seed=seed)`` until success has held for
    ``success_hold`` steps or the episode truncates. ``on_frame(env)`` is called at every recorded frame,
    before its action is taken (e.g. to render the cameras' raw RGB-D, ``scripts/import_example.py``)."""
    if success_hold < 1:
        raise ValueError(f"success_hold must be >= 1, got {success_hold}")
    obs, info = env.reset(seed=seed)
    observed = [key for key in _RECORDED if key in obs]
    buffers: dict[str, list[np.ndarray]] = {key: [] for key in (*observed, "action", "crop_count", "env_state")}
    run, success_step = 0, -1
    for step in range(env.max_steps):
        with warnings.catch_warnings():
            # MetaWorld's policies warn whenever a gain saturates; the env clips, as intended.
            warnings.simplefilter("ignore", UserWarning)
            action = np.clip(policy.get_action(env.last_raw_obs), -1.0, 1.0).astype(np.float32)
        for key in observed:
            buffers[key].append(obs[key])
        if on_frame is not None:
            on_frame(env)
        buffers["action"].append(action)
        buffers["crop_count"].append(np.int32(info["crop_count"]))
        buffers["env_state"].append(env.last_raw_obs.astype(np.float32))  # the simulator's state at o_t
        obs, _, _, truncated, info = env.step(action)
        run = run + 1 if info["success"] else 0
        if run == success_hold:
            success_step = step - success_hold + 1
            break
        if truncated:
            break
    frames = {key: np.stack(values) for key, values in buffers.items()}
    return Demonstration(frames, seed, success_step >= 0, success_step)
