"""LightningModules: thin wiring of models, losses, optimisers and logging."""

from lift3dvla.training.gcmae import GCMAE
from lift3dvla.training.policy import SingleTaskPolicy
from lift3dvla.training.vla import LayerwiseVLA

__all__ = ["GCMAE", "LayerwiseVLA", "SingleTaskPolicy"]
