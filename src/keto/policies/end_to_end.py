"""The End-to-End baseline (Sec. V-B): the action comes straight from the cloud.

No keypoints and no QP: the :class:`~keto.models.action_net.ActionGenerator` decodes 256
candidate actions (relative to the tool's canonical frame and the task's target / force
direction), its evaluator scores them, and the best one is converted back with this
observation's target and receiver. That is why this is a plain :class:`Policy`, not a
:class:`KeypointPolicy`.

**The grasp is the robot's.** Every keypoint policy executes the top-down antipodal grasp
candidate nearest its grasp point (:func:`~keto.policies.base.grasp_keypoints`): the grasp
sampler belongs to the robot, not to a method. So by default End-to-End does too
(:func:`snap_action`), and only the paper's version (``snap_grasp=False``, method
``end-to-end-raw``) executes the decoded grasp as it is.

Snapping the grasp alone would break the action: the decoded final pose was computed for the
decoded grasp. The network's intent is where the *tool* ends, so the final pose moves with the
grasp change. In planar poses (x, y, yaw) with composition ``a * b`` (``b`` expressed in ``a``'s
frame): grasping the tool (pose ``T``) with the hand at ``G`` fixes the tool in the hand as
``G^-1 T``, and the hand's final pose ``F`` puts the tool at ``F G^-1 T``. The decoded action
``(G_d, F_d)`` puts it at ``F_d G_d^-1 T``; with the snapped grasp ``G_s`` the same tool pose
needs ``F_s = F_d (G_d^-1 G_s)``: the final pose moves by the grasp change expressed in the
decoded grasp's frame, which is fixed to the tool. Written out, with ``turn = yaw_F_d - yaw_G_d``
(the tool's turn in the hand's motion):

* final yaw: ``yaw_F_s = yaw_F_d + (yaw_G_s - yaw_G_d)``, so the turn is unchanged;
* final position: ``p_F_s = p_F_d + R(turn) (p_G_s - p_G_d)``: the grasp offset turns with the tool.

A candidate heading and its opposite are the same parallel-jaw grasp; the robot picks which to use
(:func:`keto.sim.robot.choose_grasp_yaw`) from the grasp and end positions and the turn, none of
which depends on which of the two the candidate names, so nothing here needs to choose. Heights
need nothing either: the env sets the final height from the executed grasp height, so the tool
keeps its height above the table. With no feasible candidate the
decoded grasp is kept, as for keypoint policies; the trial then says whether it holds.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from keto.grasping import NoGraspError, sample_grasps, select_grasp
from keto.models.action_net import CANDIDATES, ActionGenerator, wrap
from keto.policies.base import Policy, explored_rank
from keto.policies.heuristic import validate_cloud


def regrasp(action: np.ndarray, grasp: np.ndarray) -> np.ndarray:
    """``action`` (7 numbers) executed with ``grasp`` (x, y, z, yaw) instead of its own grasp,
    the final pose moved so that the tool ends where ``action`` put it (see the module docstring)."""
    action = np.asarray(action, dtype=np.float64)
    grasp = np.asarray(grasp, dtype=np.float64)
    turn = action[6] - action[3]
    c, s = np.cos(turn), np.sin(turn)
    dx, dy = grasp[:2] - action[:2]
    final_xy = action[4:6] + np.array([c * dx - s * dy, s * dx + c * dy])
    final_yaw = float(wrap(action[6] + grasp[3] - action[3]))
    return np.array([*grasp[:4], *final_xy, final_yaw], dtype=np.float64)


def snap_action(action: np.ndarray, points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``action`` with its grasp replaced by the nearest top-down antipodal grasp candidate
    sampled from ``points`` (:func:`keto.grasping.select_grasp`), and its final pose moved with
    the grasp (:func:`regrasp`); unchanged when the cloud offers no candidate."""
    try:
        pose, _ = select_grasp(sample_grasps(points, rng), action[:3])
    except (NoGraspError, ValueError):
        return np.asarray(action, dtype=np.float64)
    return regrasp(action, pose)


class EndToEndPolicy(Policy):
    """The decoded best action (or, with ``explore``, one from the better half), its grasp
    snapped to a candidate unless ``snap_grasp`` is False."""

    name = "end-to-end"

    def __init__(self, task: str, checkpoint: str | Path | ActionGenerator, explore: float = 0.0,
                 candidates: int = CANDIDATES, snap_grasp: bool = True) -> None:
        self.model = checkpoint if isinstance(checkpoint, ActionGenerator) else ActionGenerator.load(checkpoint, task)
        self.task = task
        self.explore = explore
        self.candidates = candidates
        self.snap_grasp = snap_grasp
        self.name = "end-to-end" if snap_grasp else "end-to-end-raw"
        self.version = str(self.model.meta.get("data_hash", "untrained"))

    def decoded(self, obs, rng: np.random.Generator) -> np.ndarray:
        """The network's action for ``obs`` as decoded (what ``end-to-end-raw`` executes)."""
        points = validate_cloud(obs["points"])
        target = np.asarray(obs["target"], dtype=np.float64)
        receiver = np.asarray(obs["receiver"], dtype=np.float64)
        scored = self.model.propose(points, target, receiver, rng, self.candidates)
        pick = explored_rank(len(scored.scores), self.explore, rng)
        return np.asarray(scored.actions[pick], dtype=np.float64)

    def act(self, obs, rng, privileged=None) -> np.ndarray:
        action = self.decoded(obs, rng)
        if not self.snap_grasp:
            return action
        return snap_action(action, validate_cloud(obs["points"]), rng)
