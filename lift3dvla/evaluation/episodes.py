"""One rollout of a policy in one environment, and the seed ranges evaluations use."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from lift3dvla.envs.tasks import EVAL_SEED_OFFSET

SEEDS_PER_EVAL_SEED = 10_000
# MetaWorld's per-step flags of a task's stages, where the task reports them (pick-and-place tasks: both):
# the first step each was set says how far a failed rollout got.
PHASES = ("near_object", "grasp_success")


def evaluation_seeds(seed: int, episodes: int) -> list[int]:
    """Initial-state seeds of ``episodes`` rollouts under evaluation seed ``seed``: disjoint from the
    demonstrations' seeds (< EVAL_SEED_OFFSET) and from every other evaluation seed's."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if not 0 <= episodes <= SEEDS_PER_EVAL_SEED or seed < 0:
        raise ValueError(f"seed must be >= 0 and episodes <= {SEEDS_PER_EVAL_SEED}, got seed={seed}, episodes={episodes}")
    start = EVAL_SEED_OFFSET + seed * SEEDS_PER_EVAL_SEED
    return list(range(start, start + episodes))


@dataclass
class EpisodeResult:
    """What one rollout did. ``error`` is set (and ``success`` False) when the rollout crashed.
    ``phases``: the first step each of MetaWorld's stage flags (``PHASES``) was set, None if never,
    for the flags the task reports; ``closest_obj_to_target``: the least object-goal distance (m)."""

    task: str
    seed: int
    success: bool
    first_success_step: int | None
    episode_return: float
    steps: int
    error: str | None = None
    phases: dict[str, int | None] = field(default_factory=dict)
    closest_obj_to_target: float | None = None
    frames: list = field(default_factory=list, repr=False)

    def to_json(self) -> dict:
        return {k: v for k, v in asdict(self).items() if k != "frames"}


def run_episode(
    policy, env, task: str, seed: int, max_steps: int = 200, record: bool = False, stop_on_success: bool = True
) -> EpisodeResult:
    """Roll ``policy`` out from the initial state of ``seed``; success is ``info["success"]`` at any
    step (Lift3D's protocol), so the episode may stop there. With ``record`` the env's RGB renders
    are kept in ``frames``."""
    policy.reset()
    obs, _ = env.reset(seed=seed)
    frames = [env.render()] if record else []
    total, first_success, phases, closest = 0.0, None, {}, None
    for step in range(1, max_steps + 1):
        action = np.clip(policy.act(obs), -1.0, 1.0)
        obs, reward, terminated, truncated, info = env.step(action)
        total += float(reward)
        if record:
            frames.append(env.render())
        if info["success"] and first_success is None:
            first_success = step
        for phase in PHASES:
            if phase in info and phases.get(phase) is None:
                phases[phase] = step if info[phase] else None
        if "obj_to_target" in info:
            closest = min(float(info["obj_to_target"]), closest if closest is not None else np.inf)
        if terminated or truncated or (stop_on_success and first_success is not None):
            break
    return EpisodeResult(task, seed, first_success is not None, first_success, total, step, phases=phases,
                         closest_obj_to_target=closest, frames=frames)
