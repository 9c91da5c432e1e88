"""Lightning callbacks: side effects (exports, views, throughput, rollouts, BatchNorm statistics, feature probes) kept out of the modules."""

from lift3dvla.callbacks.export import EncoderExport
from lift3dvla.callbacks.point_views import PointCloudViews
from lift3dvla.callbacks.precise_bn import PreciseBatchNorm
from lift3dvla.callbacks.probe import FeatureProbe
from lift3dvla.callbacks.rollout import RolloutEvaluation
from lift3dvla.callbacks.throughput import Throughput

__all__ = ["EncoderExport", "FeatureProbe", "PointCloudViews", "PreciseBatchNorm", "RolloutEvaluation", "Throughput"]
