"""The handcrafted keypoint baseline (the paper's Sec. V-B), which also bootstraps learning.

From the cloud alone: cluster the points (k-means, 12 clusters), find the tool's main part by
RANSAC line fitting on the cluster centres (inliers = the main part, outliers = the rest), then
place the keypoints by a per-task rule. Every rule leaves real choices to chance (which cluster,
which side, which of two strike styles): the heuristic *proposes*, the trials decide, and the
successful proposals are what the learned generator starts from. All randomness comes from the
``rng`` passed in, so a seed fixes the proposal.

The authors' per-task variants (``docs/design-notes.md`` section 6) are the starting point; two
changes are deliberate: the RANSAC here fits lines in the plane (a y-on-x regression, as in the
original, fails on vertical tools), and the hammer rule also proposes strikes along the main
part, because the Panda's grasp is weak against forces across the handle.

Per task (u: main-part direction; c: cloud centroid):

* **hammer**: grasp on a random main-part cluster; function point on a random off-line cluster
  (a hull vertex of them when there are three or more); effect across u away from c, or along u
  toward the function point (a ram strike), half the time each.
* **push**: grasp on a random interior (non-hull) cluster; function point = the cluster nearest
  the inliers of a line fitted to a random cluster's neighbourhood (a flat edge); effect across
  that edge, away from the grasp.
* **reach**: grasp on a random interior cluster; function point = the more isolated end of the
  main line (sometimes of the line through the remaining clusters); effect outward along it.
* **pull**: grasp on a random main-part cluster; function point on a random off-line cluster;
  effect from the function point toward the grasp, turned by +-45 degrees.
"""

from __future__ import annotations

import numpy as np
from scipy.cluster.vq import kmeans2
from scipy.spatial import ConvexHull, QhullError

from keto.keypoints import Keypoints
from keto.policies.base import KeypointPolicy

CLUSTERS = 12
RANSAC_TRIALS = 100
RANSAC_THRESHOLD = 0.012  # m: a 2-4 cm thick part's centres lie within this of its axis
MIN_GRASP_HEIGHT = 0.015
EFFECT_LENGTH = 0.05


def validate_cloud(points: np.ndarray) -> np.ndarray:
    """A finite (N, 3) cloud with enough points, or a one-line ValueError."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"point cloud must have shape (N, 3), got {points.shape}")
    if len(points) < CLUSTERS:
        raise ValueError(f"point cloud has {len(points)} points; at least {CLUSTERS} are needed")
    if not np.all(np.isfinite(points)):
        raise ValueError("point cloud contains NaN or infinite values")
    return points


def cluster_centres(points: np.ndarray, rng: np.random.Generator, k: int = CLUSTERS) -> np.ndarray:
    """(k, 3) k-means centres of the cloud (k-means++ start drawn from ``rng``)."""
    centres, labels = kmeans2(points, k, minit="++", seed=rng, iter=20)
    # an empty cluster keeps a stale centre; drop it
    used = np.bincount(labels, minlength=k) > 0
    return centres[used]


def ransac_line(xy: np.ndarray, rng: np.random.Generator, threshold: float = RANSAC_THRESHOLD,
                trials: int = RANSAC_TRIALS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fit a 2-D line: (point on it, unit direction, inlier mask), refined by PCA on the inliers."""
    n = len(xy)
    best = np.zeros(n, dtype=bool)
    for _ in range(trials):
        i, j = rng.choice(n, size=2, replace=False)
        d = xy[j] - xy[i]
        norm = np.linalg.norm(d)
        if norm < 1e-6:
            continue
        normal = np.array([-d[1], d[0]]) / norm
        inliers = np.abs((xy - xy[i]) @ normal) < threshold
        if inliers.sum() > best.sum():
            best = inliers
    if best.sum() < 2:
        best = np.ones(n, dtype=bool)
    centre = xy[best].mean(axis=0)
    _, _, vt = np.linalg.svd(xy[best] - centre, full_matrices=False)
    return centre, vt[0], best


def hull_vertices(xy: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Indices of the 2-D convex hull vertices (all points when degenerate)."""
    if len(xy) < 3:
        return np.arange(len(xy))
    try:
        # a sub-millimetre jitter keeps Qhull away from exactly collinear centres
        return ConvexHull(xy + rng.normal(0, 1e-4, xy.shape)).vertices
    except QhullError:
        return np.arange(len(xy))


def unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v)
    return v / n if n > 1e-9 else np.array([1.0, 0.0])


def perpendicular(v: np.ndarray) -> np.ndarray:
    return np.array([-v[1], v[0]])


class HeuristicPolicy(KeypointPolicy):
    """Randomised, seeded handcrafted keypoints for ``task``."""

    name = "heuristic"

    def __init__(self, task: str) -> None:
        if task not in ("hammer", "push", "reach", "pull"):
            raise ValueError(f"the heuristic has no rule for task {task!r}")
        self.task = task

    def keypoints(self, obs, rng, privileged=None) -> Keypoints:
        points = validate_cloud(obs["points"])
        centres = cluster_centres(points, rng)
        xy = centres[:, :2]
        origin, direction, inliers = ransac_line(xy, rng)
        grasp_xy, function_xy, effect = getattr(self, f"_{self.task}")(xy, origin, direction, inliers, rng)
        grasp = self._lift_to_surface(points, grasp_xy)
        function = np.array([function_xy[0], function_xy[1], grasp[2]])
        yaw = float(np.arctan2(direction[1], direction[0]))
        return Keypoints(grasp, yaw, function, function + EFFECT_LENGTH * np.append(unit(effect), 0.0))

    # -- rules ------------------------------------------------------------------------------------
    def _hammer(self, xy, origin, direction, inliers, rng):
        grasp = xy[rng.choice(np.flatnonzero(inliers))]
        off = xy[~inliers]
        if len(off) >= 3:
            function = off[rng.choice(hull_vertices(off, rng))]
        elif len(off) > 0:
            function = off[rng.integers(len(off))]
        else:
            function = xy[rng.integers(len(xy))]
        if rng.random() < 0.5:
            effect = perpendicular(unit(function - grasp))
            if effect @ (function - xy.mean(axis=0)) < 0:
                effect = -effect
        else:
            effect = direction if direction @ (function - grasp) >= 0 else -direction
        return grasp, function, effect

    def _push(self, xy, origin, direction, inliers, rng):
        hull = set(hull_vertices(xy, rng).tolist())
        interior = [i for i in range(len(xy)) if i not in hull] or list(range(len(xy)))
        grasp = xy[rng.choice(interior)]
        seed = rng.integers(len(xy))
        near = np.argsort(np.linalg.norm(xy - xy[seed], axis=1))[:7]
        _, edge, local = ransac_line(xy[near], rng)
        mean = xy[near][local].mean(axis=0)
        function = xy[np.argmin(np.linalg.norm(xy - mean, axis=1))]
        effect = perpendicular(edge)
        if effect @ (function - grasp) < 0:
            effect = -effect
        return grasp, function, effect

    def _reach(self, xy, origin, direction, inliers, rng):
        hull = set(hull_vertices(xy, rng).tolist())
        interior = [i for i in range(len(xy)) if i not in hull] or list(range(len(xy)))
        grasp = xy[rng.choice(interior)]
        if rng.random() < 0.25 and (~inliers).sum() > 1:
            origin, direction, sub = ransac_line(xy[~inliers], rng)
            members = xy[~inliers][sub]
        else:
            members = xy[inliers]
        along = (members - origin) @ direction
        ends = [members[np.argmin(along)], members[np.argmax(along)]]
        # the more isolated end is the tip: its 6th-nearest centre is furthest away
        k = min(6, len(xy) - 1)
        isolation = [np.sort(np.linalg.norm(xy - e, axis=1))[k] for e in ends]
        function = ends[int(np.argmax(isolation))]
        effect = direction if direction @ (function - origin) >= 0 else -direction
        return grasp, function, effect

    def _pull(self, xy, origin, direction, inliers, rng):
        grasp = xy[rng.choice(np.flatnonzero(inliers))]
        off = np.flatnonzero(~inliers)
        function = xy[rng.choice(off)] if len(off) else xy[rng.integers(len(xy))]
        turn = rng.choice([-1.0, 1.0]) * np.pi / 4
        c, s = np.cos(turn), np.sin(turn)
        effect = np.array([[c, -s], [s, c]]) @ unit(grasp - function)
        return grasp, function, effect

    @staticmethod
    def _lift_to_surface(points: np.ndarray, xy: np.ndarray) -> np.ndarray:
        """Grasp height from the cloud: 1 cm below the local top, fingertips off the table."""
        near = np.linalg.norm(points[:, :2] - xy, axis=1) < 0.015
        top = points[near, 2].max() if near.any() else points[:, 2].max()
        return np.array([xy[0], xy[1], max(float(top) - 0.01, MIN_GRASP_HEIGHT)])
