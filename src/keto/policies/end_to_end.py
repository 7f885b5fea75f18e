"""The End-to-End baseline (Sec. V-B): the action comes straight from the cloud.

No keypoints, no grasp selection among sampled grasp candidates and no QP: the
:class:`~keto.models.action_net.ActionGenerator` decodes 256 candidate actions (relative to the
tool's canonical frame and the task's target / force direction), its evaluator scores them, and
the best one, converted back with this observation's target and receiver, is executed as is.
That is why this is a plain :class:`Policy`, not a :class:`KeypointPolicy`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from keto.models.action_net import CANDIDATES, ActionGenerator
from keto.policies.base import Policy, explored_rank
from keto.policies.heuristic import validate_cloud


class EndToEndPolicy(Policy):
    name = "end-to-end"

    def __init__(self, task: str, checkpoint: str | Path | ActionGenerator, explore: float = 0.0,
                 candidates: int = CANDIDATES) -> None:
        self.model = checkpoint if isinstance(checkpoint, ActionGenerator) else ActionGenerator.load(checkpoint, task)
        self.task = task
        self.explore = explore
        self.candidates = candidates
        self.version = str(self.model.meta.get("data_hash", "untrained"))

    def act(self, obs, rng, privileged=None) -> np.ndarray:
        points = validate_cloud(obs["points"])
        target = np.asarray(obs["target"], dtype=np.float64)
        receiver = np.asarray(obs["receiver"], dtype=np.float64)
        scored = self.model.propose(points, target, receiver, rng, self.candidates)
        pick = explored_rank(len(scored.scores), self.explore, rng)
        return np.asarray(scored.actions[pick], dtype=np.float64)
