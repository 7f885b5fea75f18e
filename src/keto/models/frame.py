"""The canonical tool frame: where the networks see every cloud and keypoint triple.

A cloud is moved so that its centroid sits at the origin (in x and y; heights above the table
are kept, they matter for grasping) and turned so that its principal axis in the plane lies
along +x, the sign chosen so that the cloud's third moment along that axis is positive: the long
thin tail of the distribution, such as a hammer's handle, points to +x and its head to -x.
Predictions made in this frame are moved back with the inverse transform, so a tool that is
shifted and turned on the table gets keypoints that are shifted and turned with it: the
generator is invariant by construction, not by luck.

For nearly symmetric tools the sign (and for round blobs the axis) is ill-defined; training adds a
small random turn to every example so that the networks tolerate the frame's wobble there.
Coordinates are divided by :data:`SCALE` so that a tool spans a few units.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SCALE = 0.1  # metres per network unit


@dataclass(frozen=True)
class CanonicalFrame:
    """A planar rigid transform: world = R(yaw) @ canonical * SCALE + centre (x, y); z unchanged."""

    centre: np.ndarray  # (2,)
    yaw: float

    @staticmethod
    def of(points: np.ndarray) -> CanonicalFrame:
        xy = np.asarray(points, dtype=np.float64)[:, :2]
        centre = xy.mean(axis=0)
        rel = xy - centre
        _, vecs = np.linalg.eigh(rel.T @ rel)
        axis = vecs[:, -1]
        if np.sum((rel @ axis) ** 3) < 0:
            axis = -axis
        return CanonicalFrame(centre, float(np.arctan2(axis[1], axis[0])))

    def _rot(self, sign: float) -> np.ndarray:
        c, s = np.cos(self.yaw), np.sin(sign * self.yaw)
        return np.array([[c, -s], [s, c]])

    def to_canonical(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) world points to canonical network units."""
        points = np.asarray(points, dtype=np.float64)
        xy = (points[..., :2] - self.centre) @ self._rot(1.0)  # row-vector form of R(-yaw)
        return np.concatenate([xy, points[..., 2:3]], axis=-1) / SCALE

    def to_world(self, points: np.ndarray) -> np.ndarray:
        points = np.asarray(points, dtype=np.float64) * SCALE
        xy = points[..., :2] @ self._rot(-1.0) + self.centre  # row-vector form of R(yaw)
        return np.concatenate([xy, points[..., 2:3]], axis=-1)

    def direction_to_canonical(self, v: np.ndarray) -> np.ndarray:
        """(..., 2) planar directions into the frame (no translation, no scale)."""
        return np.asarray(v, dtype=np.float64)[..., :2] @ self._rot(1.0)

    def direction_to_world(self, v: np.ndarray) -> np.ndarray:
        return np.asarray(v, dtype=np.float64)[..., :2] @ self._rot(-1.0)
