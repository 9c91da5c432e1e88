"""Lightning callbacks: side effects (exports, views, throughput, rollouts) kept out of the modules."""

from lift3dvla.callbacks.export import EncoderExport
from lift3dvla.callbacks.point_views import PointCloudViews
from lift3dvla.callbacks.rollout import RolloutEvaluation
from lift3dvla.callbacks.throughput import Throughput

__all__ = ["EncoderExport", "PointCloudViews", "RolloutEvaluation", "Throughput"]
