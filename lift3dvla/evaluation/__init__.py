"""Rollout evaluation in MetaWorld, in layers: one episode, many episodes across worker processes."""

from lift3dvla.evaluation.episodes import EpisodeResult, evaluation_seeds, run_episode
from lift3dvla.evaluation.loading import load_encoder, load_policy
from lift3dvla.evaluation.rollouts import evaluate, summarize, wilson_interval

__all__ = ["EpisodeResult", "evaluate", "evaluation_seeds", "load_encoder", "load_policy", "run_episode", "summarize", "wilson_interval"]
