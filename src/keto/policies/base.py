"""The policy interface.

A policy maps one observation to one action. Keypoint policies produce a
:class:`~keto.keypoints.Keypoints` triple and share the keypoint -> action path, so every
keypoint source (oracle, heuristic, later the learned generator) is executed the same way.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import numpy as np

from keto.keypoints import Keypoints, keypoints_to_action


class Policy(ABC):
    """Maps an observation to the env's 7-number action."""

    name: str = ""
    version: str = "1"
    #: True when the policy reads ground truth (``KetoEnv.privileged()``) a real robot lacks
    privileged: bool = False

    @abstractmethod
    def act(self, obs: dict[str, np.ndarray], rng: np.random.Generator,
            privileged: dict[str, Any] | None = None) -> np.ndarray:
        """The action for one episode, drawing any randomness from ``rng``."""


class KeypointPolicy(Policy):
    """A policy defined by its keypoints; the action follows from them."""

    @abstractmethod
    def keypoints(self, obs: dict[str, np.ndarray], rng: np.random.Generator,
                  privileged: dict[str, Any] | None = None) -> Keypoints:
        """Grasp, function and effect points for this observation."""

    def act(self, obs, rng, privileged=None) -> np.ndarray:
        return self.action_for(self.keypoints(obs, rng, privileged), obs)

    def action_for(self, kp: Keypoints, obs: dict[str, np.ndarray]) -> np.ndarray:
        """The action that executes keypoints ``kp`` for this observation's task keypoints."""
        return keypoints_to_action(kp, obs["target"].astype(np.float64), obs["receiver"].astype(np.float64))
