"""Policies: plain ``nn.Module``s holding their encoder, normalisers and head, with the contract every
evaluator uses (``reset``, ``act``, ``predict_action_chunk``, ``compute_loss``; LeRobot's modeling files).
``lift3dvla.training`` wraps them for fitting; ``lift3dvla.evaluation`` rebuilds them from checkpoints."""

from lift3dvla.policies.base import Policy, observation_batch
from lift3dvla.policies.checkpoint import POLICY_CLASSES, POLICY_FORMAT, policy_record, upgrade_checkpoint
from lift3dvla.policies.mlp import MLPPolicy
from lift3dvla.policies.vla import VLAPolicy

__all__ = ["MLPPolicy", "POLICY_CLASSES", "POLICY_FORMAT", "Policy", "VLAPolicy", "observation_batch", "policy_record",
           "upgrade_checkpoint"]
