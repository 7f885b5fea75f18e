"""The policy interface.

A policy maps one observation to one action. Keypoint policies produce a
:class:`~keto.keypoints.Keypoints` triple and share the keypoint -> action path, so every
keypoint source (oracle, heuristic, later the learned generator) is executed the same way.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import numpy as np

from keto.grasping import NoGraspError, sample_grasps, select_grasp
from keto.keypoints import Keypoints
from keto.optimize import Workspace, solve_pose

#: where the final grasp point may be: inside the Panda's comfortable reach at table height
WORKSPACE = Workspace(x_min=0.28, x_max=0.72, y_min=-0.42, y_max=0.42)
#: the final grasp point keeps this far from the target point, so the hand never lands on the objects
STANDOFF = 0.06
#: below this grasp-function distance (m) the keypoints fix no tool heading
MIN_LEVER = 0.005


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

    #: choose the executed grasp among grasp candidates sampled from the cloud (the paper's
    #: grasp selection); the oracle turns this off, its grasps come from the true geometry
    select_grasp: bool = True

    def act(self, obs, rng, privileged=None) -> np.ndarray:
        return self.action_for(self.keypoints(obs, rng, privileged), obs, rng)

    def action_for(self, kp: Keypoints, obs: dict[str, np.ndarray], rng: np.random.Generator) -> np.ndarray:
        """The action that executes keypoints ``kp``: the grasp candidate nearest the grasp point,
        then the paper's QP for the final pose, relative to that grasp."""
        if self.select_grasp:
            kp = grasp_keypoints(kp, obs["points"], rng)
        return keypoints_to_action(kp, obs["target"].astype(np.float64), obs["receiver"].astype(np.float64))


def explored_rank(count: int, explore: float, rng: np.random.Generator) -> int:
    """Which of ``count`` candidates (best first) a learned policy acts on: the best, or with
    probability ``explore`` one drawn from the better half, so collected trials also label
    candidates the model does not rank first."""
    if explore > 0 and rng.random() < explore:
        return int(rng.integers(max(1, count // 2)))
    return 0


def grasp_keypoints(kp: Keypoints, points: np.ndarray, rng: np.random.Generator) -> Keypoints:
    """``kp`` with its grasp replaced by the nearest top-down antipodal grasp candidate.

    With no feasible candidate the keypoint's own grasp is kept: the trial then tells whether it
    holds, and its failure is a label like any other.
    """
    try:
        pose, _ = select_grasp(sample_grasps(points, rng), kp.grasp)
    except (NoGraspError, ValueError):
        return kp
    return Keypoints(np.asarray(pose[:3], dtype=np.float64), float(pose[3]), kp.function, kp.effect)


def keypoints_to_action(kp: Keypoints, target: np.ndarray, receiver: np.ndarray, *,
                        workspace: Workspace | None = WORKSPACE, standoff: float = STANDOFF) -> np.ndarray:
    """The env action (grasp x, y, z, yaw, x_T, y_T, theta_T) for a keypoint triple.

    The final pose comes from the action QP (:func:`keto.optimize.solve_pose`) with the final
    grasp point kept in ``workspace`` and ``standoff`` away from the target point; pass
    ``workspace=None, standoff=0`` for the unconstrained rigid placement.
    """
    if np.linalg.norm(np.asarray(kp.grasp[:2]) - np.asarray(kp.function[:2])) < MIN_LEVER:
        # a function point on the grasp point fixes no heading: the hand itself goes to the target
        return np.array([*kp.grasp[:3], kp.grasp_yaw, *np.asarray(target[:2]), kp.grasp_yaw], dtype=np.float64)
    obstacles = [np.asarray(target[:2], dtype=np.float64)] if standoff > 0 else []
    sol = solve_pose(kp, target, receiver, workspace=workspace, obstacles=obstacles, standoff=standoff)
    return np.array([*kp.grasp[:3], kp.grasp_yaw, *sol.grasp_xy, sol.yaw], dtype=np.float64)
