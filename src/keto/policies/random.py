"""A random baseline: a random grasp on the observed cloud and a random final pose near the target."""

from __future__ import annotations

import numpy as np

from keto.policies.base import Policy


class RandomPolicy(Policy):
    name = "random"

    def act(self, obs, rng, privileged=None) -> np.ndarray:
        points = obs["points"].astype(np.float64)
        point = points[rng.integers(len(points))]
        z = float(np.clip(point[2] - 0.01, 0.015, 0.05))
        final = obs["target"][:2].astype(np.float64) + rng.uniform(-0.25, 0.25, 2)
        return np.array([point[0], point[1], z, rng.uniform(-np.pi, np.pi), *final, rng.uniform(-np.pi, np.pi)])
