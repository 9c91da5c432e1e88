"""Neural network modules (plain nn.Modules: no trainer logic)."""

from lift3dvla.models.encoder import DEFAULT_WORKSPACE, EncoderOutput, LiftedPointEncoder
from lift3dvla.models.files import load_encoder, load_lifted_encoder, read_weights_file
from lift3dvla.models.heads import MLPActionHead
from lift3dvla.models.lifting import VirtualPlaneEmbedding, face_coordinates
from lift3dvla.models.normalize import Normalizer
from lift3dvla.models.pointnet import PointNetEncoder
from lift3dvla.models.tokenizer import PointTokenizer, PointTokens

__all__ = [
    "DEFAULT_WORKSPACE",
    "EncoderOutput",
    "LiftedPointEncoder",
    "MLPActionHead",
    "Normalizer",
    "PointNetEncoder",
    "PointTokenizer",
    "PointTokens",
    "VirtualPlaneEmbedding",
    "face_coordinates",
    "load_encoder",
    "load_lifted_encoder",
    "read_weights_file",
]
