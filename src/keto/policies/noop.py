"""The do-nothing baseline: the gripper closes in empty air and nothing else moves."""

from __future__ import annotations

import numpy as np

from keto.policies.base import Policy

#: a point in free space above the table, away from the tool spawn region and every task's objects
EMPTY_AIR = (0.45, 0.30, 0.12)


class NoopPolicy(Policy):
    name = "noop"

    def act(self, obs, rng, privileged=None) -> np.ndarray:
        x, y, z = EMPTY_AIR
        return np.array([x, y, z, 0.0, x, y, 0.0])
