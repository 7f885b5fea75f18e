"""KETO: keypoints from the learned generator (CVAE proposals scored by the evaluator).

The policy runs the same keypoint -> grasp selection -> pose -> motion path as the heuristic;
only the keypoint source differs. ``explore`` > 0 makes it try, with that probability, a
candidate drawn from the upper half of the scored proposals instead of the best one, which is
what self-supervised rounds use to keep gathering informative failures.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from keto.keypoints import Keypoints
from keto.models.generator import CANDIDATES, KeypointGenerator
from keto.policies.base import KeypointPolicy, explored_rank
from keto.policies.heuristic import validate_cloud


class KetoPolicy(KeypointPolicy):
    name = "keto"

    def __init__(self, task: str, checkpoint: str | Path | KeypointGenerator, explore: float = 0.0,
                 candidates: int = CANDIDATES) -> None:
        self.model = checkpoint if isinstance(checkpoint, KeypointGenerator) else KeypointGenerator.load(checkpoint, task)
        self.task = task
        self.explore = explore
        self.candidates = candidates
        self.version = str(self.model.meta.get("data_hash", "untrained"))

    def keypoints(self, obs, rng, privileged=None) -> Keypoints:
        points = validate_cloud(obs["points"])
        scored = self.model.propose(points, rng, self.candidates)
        pick = explored_rank(len(scored.scores), self.explore, rng)
        g, f, e = scored.keypoints[pick]
        # until a grasp candidate is selected, hold the part around the grasp along its main axis
        yaw = _local_axis(points, g)
        return Keypoints(g, yaw, f, e)


def _local_axis(points: np.ndarray, centre: np.ndarray, radius: float = 0.04) -> float:
    near = points[np.linalg.norm(points[:, :2] - centre[:2], axis=1) < radius, :2]
    if len(near) < 5:
        near = points[:, :2]
    rel = near - near.mean(axis=0)
    _, vecs = np.linalg.eigh(rel.T @ rel)
    axis = vecs[:, -1]
    return float(np.arctan2(axis[1], axis[0]))
