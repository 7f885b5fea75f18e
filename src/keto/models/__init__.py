"""The learned keypoint generator: networks, the canonical frame, checkpoints."""

from keto.models.frame import SCALE, CanonicalFrame
from keto.models.generator import CANDIDATES, KeypointGenerator, Scored
from keto.models.networks import KeypointCVAE, KeypointEvaluator, NetConfig, PointNet

__all__ = ["CANDIDATES", "SCALE", "CanonicalFrame", "KeypointCVAE", "KeypointEvaluator", "KeypointGenerator",
           "NetConfig", "PointNet", "Scored"]
