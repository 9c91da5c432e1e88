"""Rollout evaluation in MetaWorld, in layers: one episode, many episodes across worker processes.

The names below load on first use (PEP 562), so that ``lift3dvla.evaluation.intervals`` and
``lift3dvla.evaluation.paper`` can be read without torch and the simulator (``sweep-report``)."""

from __future__ import annotations

import importlib

_HOMES = {
    "EpisodeResult": "episodes", "evaluation_seeds": "episodes", "run_episode": "episodes",
    "load_encoder": "loading", "load_policy": "loading", "run_checkpoint": "loading",
    "evaluate": "rollouts", "summarize": "rollouts",
    "wilson_interval": "intervals",
}

__all__ = sorted(_HOMES)


def __getattr__(name: str):
    if name not in _HOMES:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_HOMES[name]}"), name)
