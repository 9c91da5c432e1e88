"""LightningModules: thin wiring of models, losses, optimisers and logging."""

from lift3dvla.training.gcmae import GCMAE

__all__ = ["GCMAE"]
