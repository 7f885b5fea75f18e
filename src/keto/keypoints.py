"""Tool keypoints and the simple rigid keypoint -> pose computation used in step 1.

A :class:`Keypoints` triple is what every keypoint policy produces: a grasp (the grasp point
plus the gripper yaw), a function point (where the tool should touch the target) and an effect
point (function point + the direction the tool should push), all in the world frame.

:func:`keypoints_to_pose` turns them into the final planar pose of the grasp point: the tool is
turned rigidly about the vertical axis until the effect direction lines up with the task's force
direction (x_r - x_t), then shifted until the function point sits on the target point x_t.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Keypoints:
    """Tool keypoints in the world frame (m); ``grasp_yaw`` in radians."""

    grasp: np.ndarray
    grasp_yaw: float
    function: np.ndarray
    effect: np.ndarray

    def as_array(self) -> np.ndarray:
        """(3, 3) rows grasp, function, effect."""
        return np.stack([self.grasp, self.function, self.effect])


def rotation_2d(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s], [s, c]])


def keypoints_to_pose(kp: Keypoints, target: np.ndarray, receiver: np.ndarray) -> tuple[np.ndarray, float]:
    """(x_T, theta_T): the grasp point's final xy and the gripper's final yaw."""
    effect = np.asarray(kp.effect[:2]) - np.asarray(kp.function[:2])
    force = np.asarray(receiver[:2]) - np.asarray(target[:2])
    turn = float(np.arctan2(force[1], force[0]) - np.arctan2(effect[1], effect[0]))
    final_xy = np.asarray(target[:2]) + rotation_2d(turn) @ (np.asarray(kp.grasp[:2]) - np.asarray(kp.function[:2]))
    return final_xy, kp.grasp_yaw + turn


def keypoints_to_action(kp: Keypoints, target: np.ndarray, receiver: np.ndarray) -> np.ndarray:
    """The env action (grasp x, y, z, yaw, x_T, y_T, theta_T) for a keypoint triple."""
    final_xy, final_yaw = keypoints_to_pose(kp, target, receiver)
    return np.array([*kp.grasp[:3], kp.grasp_yaw, *final_xy, final_yaw], dtype=np.float64)
