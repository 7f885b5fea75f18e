"""Tool keypoints: what every keypoint policy produces.

A :class:`Keypoints` triple is a grasp (the grasp point plus the gripper yaw), a function point
(where the tool should touch the target) and an effect point (function point + the direction the
tool should push), all in the world frame. :mod:`keto.optimize` turns them into the tool's final
pose.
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
