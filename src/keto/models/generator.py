"""The keypoint generator: propose with the CVAE, score with the evaluator, keep the best.

Checkpoints (safetensors + config.json, strictly validated on load) come from
:class:`keto.models.checkpoint.ModelPair`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from keto.keypoints import Keypoints
from keto.models.checkpoint import CANDIDATES, ModelPair
from keto.models.frame import CanonicalFrame
from keto.models.networks import KeypointCVAE, KeypointEvaluator

FORMAT = "keto-keypoint-generator"
FORMAT_VERSION = 1
EFFECT_LENGTH = 0.05


def triples_to_canonical(frame: CanonicalFrame, keypoints: np.ndarray) -> np.ndarray:
    """(..., 3, 3) world rows grasp/function/effect -> (..., 8) canonical triples."""
    g = frame.to_canonical(keypoints[..., 0, :])
    f = frame.to_canonical(keypoints[..., 1, :])
    e = frame.direction_to_canonical(keypoints[..., 2, :2] - keypoints[..., 1, :2])
    e = e / np.maximum(np.linalg.norm(e, axis=-1, keepdims=True), 1e-9)
    return np.concatenate([g, f, e], axis=-1)


def triples_to_world(frame: CanonicalFrame, triples: np.ndarray) -> np.ndarray:
    """(..., 8) canonical triples -> (..., 3, 3) world rows grasp/function/effect point."""
    g = frame.to_world(triples[..., 0:3])
    f = frame.to_world(triples[..., 3:6])
    e = frame.direction_to_world(triples[..., 6:8])
    e = e / np.maximum(np.linalg.norm(e, axis=-1, keepdims=True), 1e-9)
    effect = f + EFFECT_LENGTH * np.concatenate([e, np.zeros(e.shape[:-1] + (1,))], axis=-1)
    return np.stack([g, f, effect], axis=-2)


@dataclass
class Scored:
    """Candidates for one cloud, best first."""

    keypoints: np.ndarray  # (C, 3, 3) world
    scores: np.ndarray  # (C,) probability of success


class KeypointGenerator(ModelPair):
    """A task's keypoint CVAE + evaluator pair with their config."""

    FORMAT = FORMAT
    FORMAT_VERSION = FORMAT_VERSION
    KIND = "keto keypoint generator"
    CVAE = KeypointCVAE
    EVALUATOR = KeypointEvaluator

    # -- inference ------------------------------------------------------------------------------------
    @torch.no_grad()
    def propose(self, points: np.ndarray, rng: np.random.Generator, count: int = CANDIDATES) -> Scored:
        """Sample ``count`` triples, score each on its own, and sort them best first."""
        frame, canon = self.prepare(points, rng)
        generator = torch.Generator().manual_seed(int(rng.integers(2**62)))
        self.cvae.eval()
        self.evaluator.eval()
        triples = self.cvae.sample(canon, count, generator)
        logits = self.evaluator(canon, triples.unsqueeze(0))[0]
        order = torch.argsort(logits, descending=True, stable=True)
        world = triples_to_world(frame, triples[order].double().numpy())
        return Scored(world, torch.sigmoid(logits[order]).double().numpy())

    def best(self, points: np.ndarray, rng: np.random.Generator, count: int = CANDIDATES) -> Keypoints:
        scored = self.propose(points, rng, count)
        g, f, e = scored.keypoints[0]
        yaw = float(np.arctan2(f[1] - g[1], f[0] - g[0]))
        return Keypoints(g, yaw, f, e)

    @torch.no_grad()
    def score(self, points: np.ndarray, keypoints: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Success probabilities of given world triples (C, 3, 3) for one cloud."""
        frame, canon = self.prepare(points, rng)
        triples = torch.as_tensor(triples_to_canonical(frame, keypoints), dtype=torch.float32)
        self.evaluator.eval()
        return torch.sigmoid(self.evaluator(canon, triples.unsqueeze(0))[0]).double().numpy()
