"""Top-down antipodal grasp candidates for the Panda, from the tool's point cloud alone.

The camera sees only the tool's top surfaces, so a grasp is judged on the cloud's height field
and on the 2-D silhouette (footprint) of the tool:

* **Proposals.** Seed points are drawn from the cloud; the gripper heading at a seed is the
  principal axis of its nearest neighbours (the local run of the part, e.g. the handle axis),
  jittered, and a share of the proposals take a uniformly random heading. The fingers close
  across that heading (along the hand's y axis, :mod:`keto.env`).
* **Centring and height.** In the grasp frame (u along the heading, v along the closing axis)
  the points under the finger pads (|u| below the pad half-length) that stand higher than the
  fingertips are the material the fingers will close on. The grasp centre is moved along v to
  the middle of that material, and the grasp height is the local top minus 1 cm (capped so the
  fingertips stay below the outermost, i.e. widest, points), never lower than 4 mm of
  fingertip clearance above the table. Two rounds settle centre and height.
* **Fit and collisions.** The material between the pads must span at most :data:`MAX_WIDTH`
  along v (the open fingers' inner faces are 7.2 cm apart by their AABBs, 7.8 cm by their
  meshes); nothing higher than the fingertips may lie under either finger footprint at the
  open width; the hand body (its underside 3.5 cm above the grasp frame, 0.212 m across the
  closing axis) must clear every point under it. Footprints are the measured AABBs of
  ``docs/design-notes.md`` section 2 (which already carry 3-4 mm of collision margin) grown by
  :data:`SAFETY` for the gaps between the cloud's samples.
* **Lever.** The estimated centre of mass (:func:`mass_centre`) may lie at most
  :data:`MAX_LEVER` from the grasp along the closing axis: the two finger contacts hold a
  torque about the heading axis poorly, and a head grasped across with the handle hanging
  off it slips out as the tool is lifted.
* **Antipodality.** The cloud is rasterised (2.5 mm cells) into an occupancy image, closed and
  hole-filled, and blurred; the negative image gradient gives the footprint's outward normal.
  At each of the two first-contact points (the outermost material on either side) the normal
  must lie within :data:`FRICTION_CONE` of the closing direction pointing out of that side,
  so the two normals oppose each other and the squeeze stays inside both friction cones.

Quality in [0, 1] is a weighted sum of the normal alignment, the centring (the closing line's
exits symmetric about the grasp, and material along the whole pad) and the closeness to the
estimated centre of mass (a stable lift).

Everything is vectorised over (proposal, point) pairs; the generator passed in is the only
source of randomness, so the same generator state gives the same candidates.

:func:`select_grasp` then picks the candidate nearest a predicted grasp keypoint.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

__all__ = ["GraspCandidates", "NoGraspError", "mass_centre", "sample_grasps", "select_grasp"]

# -- Panda hand geometry in the grasp frame (panda_grasptarget), measured AABBs, section 8.0 --
FINGER_HALF_LENGTH = 0.0145  # finger footprint half-size along the heading (2.9 cm)
FINGER_INNER = 0.036  # inner face of an open finger from the grasp centre, along the closing axis
FINGER_OUTER = 0.0705  # outer face of an open finger (3.45 cm footprint across)
FINGERTIP_DEPTH = 0.011  # fingertips reach this far below the grasp frame
HAND_CLEARANCE = 0.035  # the hand body's underside above the grasp frame
HAND_HALF_ALONG = 0.0356  # hand body half-size along the heading
HAND_HALF_ACROSS = 0.108  # hand body half-size along the closing axis (0.212 m, asymmetric AABB)

# -- grasp rules --
SAFETY = 0.005  # footprints grow by this much: the cloud holds about one pixel in three, so gaps of 4-5 mm
#: the most the grasped material may span along the closing axis: 3 mm inside each open finger
MAX_WIDTH = 2 * (FINGER_INNER - 0.003)
MIN_WIDTH = 0.005
TABLE_CLEARANCE = 0.004  # fingertips at least this far above the table
GRASP_DEPTH = 0.010  # the grasp frame sits this far below the local top
CONTACT_MARGIN = 0.008  # the grasp frame at most this far above the outermost (widest) material
HEIGHT_TOLERANCE = 0.002  # a point this close below the fingertips already counts as touched
FRICTION_CONE = np.deg2rad(30.0)
REACH = MAX_WIDTH / 2 + FINGER_OUTER + SAFETY  # the furthest a finger gets from a seed
MAX_OFFSET = 0.003  # residual asymmetry of the material about the grasp centre
MIN_CONTACT_POINTS = 4
RIM_BAND = 0.0025  # the outermost material: within this of the extreme on each side

# -- sampling and scoring --
RESOLUTION = 0.0025  # m per occupancy pixel
MAX_PIXELS = 1024  # the raster coarsens for clouds wider than RESOLUTION * MAX_PIXELS
NORMAL_BLUR = 1.5  # px, Gaussian blur of the occupancy image before its gradient
NEIGHBOURS = 64  # points in the local principal-axis estimate
HEADING_JITTER = np.deg2rad(8.0)
RANDOM_HEADING_SHARE = 0.1  # (a tenth of these pass, against a third of the others)
LINE_HALF_WIDTH = 0.003  # a line across the pad: |u - offset| below this
LINE_OFFSETS = (0.0, -FINGER_HALF_LENGTH / 2, FINGER_HALF_LENGTH / 2)  # the closing line first
#: the mass-centre offset (m) along the heading / the closing axis at which its score falls to exp(-1/2)
COM_SCALE = (0.08, 0.04)
WEIGHTS = (0.35, 0.25, 0.40)  # alignment, centring, closeness to the mass centre
#: the most the estimated mass centre may lie from the grasp along the closing axis (m). The two
#: finger contacts resist the torque about the heading axis poorly: in simulation, grasps with
#: the true centre of mass 2-6 cm off along the closing axis held 96 % of the time, 8-12 cm only
#: about half the time (heads of T-hammers grasped across, the handle hanging off them).
MAX_LEVER = 0.06
SETTLE_ROUNDS = 2  # centre-and-height updates per proposal
ROUNDS = 4  # proposal rounds at most, each of PROPOSAL_FACTOR * count seeds
PROPOSAL_FACTOR = 2
MIN_PROPOSALS = 64
CHUNK_ENTRIES = 1 << 18  # proposals x points evaluated at once


class NoGraspError(ValueError):
    """No grasp candidate to choose from; callers record the episode as a failed grasp."""


@dataclass(frozen=True, eq=False)  # arrays: compare fields with np.array_equal
class GraspCandidates:
    """Top-down grasp candidates for one cloud, in the order they were sampled.

    Attributes:
        poses: (K, 4) grasp x, y, z (the ``panda_grasptarget`` frame) and yaw (the heading of the
            hand's x axis; the fingers close across it), world frame.
        quality: (K,) score in [0, 1], higher is better.
        widths: (K,) closing extent of the material between the fingers (m).
        alignment: (K,) cosine of the larger angle between a contact normal and the closing
            direction out of that side (1 = perfectly antipodal).
        levers: (K,) offset of the estimated mass centre from the grasp along the closing axis (m).
        contacts: (K, 2, 2) xy of the first-contact points on the -v and +v sides.
    """

    poses: np.ndarray
    quality: np.ndarray
    widths: np.ndarray
    alignment: np.ndarray
    levers: np.ndarray
    contacts: np.ndarray

    def __len__(self) -> int:
        return len(self.poses)

    @property
    def positions(self) -> np.ndarray:
        """(K, 3) grasp points."""
        return self.poses[:, :3]

    @property
    def yaws(self) -> np.ndarray:
        """(K,) gripper headings."""
        return self.poses[:, 3]

    @property
    def closing_axes(self) -> np.ndarray:
        """(K, 2) unit closing directions (the hand's y axis, across the heading)."""
        return np.stack([-np.sin(self.yaws), np.cos(self.yaws)], axis=1)

    def best(self) -> int:
        """Index of the highest-quality candidate (the first one on ties)."""
        if len(self) == 0:
            raise NoGraspError("no grasp candidates: the cloud offers no top-down grasp that fits the gripper")
        return int(np.argmax(self.quality))

    def take(self, index) -> GraspCandidates:
        """The candidates at ``index`` (an int array or boolean mask), order kept."""
        index = np.asarray(index)
        if index.dtype != bool:
            index = index.astype(int).reshape(-1)
        return GraspCandidates(self.poses[index], self.quality[index], self.widths[index],
                               self.alignment[index], self.levers[index], self.contacts[index])

    def action(self, index: int, final_xy: np.ndarray, final_yaw: float) -> np.ndarray:
        """The env action (x, y, z, yaw, x_T, y_T, theta_T) that grasps with candidate ``index``."""
        final_xy = np.asarray(final_xy, dtype=float).reshape(-1)[:2]
        return np.array([*self.poses[index], *final_xy, float(final_yaw)], dtype=np.float64)

    @classmethod
    def empty(cls) -> GraspCandidates:
        return cls(np.zeros((0, 4)), np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0), np.zeros((0, 2, 2)))


# -- input checks -------------------------------------------------------------------------------
def _as_cloud(points) -> np.ndarray:
    try:
        cloud = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"points must be an (N, 3) array of numbers ({err})") from None
    if cloud.ndim != 2 or cloud.shape[1] != 3:
        raise ValueError(f"points must be an (N, 3) array, got shape {cloud.shape}")
    if len(cloud) == 0:
        raise ValueError("points is empty: need at least one point of the tool")
    if not np.all(np.isfinite(cloud)):
        bad = int(np.count_nonzero(~np.all(np.isfinite(cloud), axis=1)))
        raise ValueError(f"points has {bad} row(s) with NaN or infinite coordinates")
    return cloud


def _as_count(count) -> int:
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 1:
        raise ValueError(f"count must be a positive integer, got {count!r}")
    return int(count)


# -- the footprint and its normals ----------------------------------------------------------------
class _Footprint:
    """The cloud's occupancy image and the outward normal field of its boundary."""

    def __init__(self, xy: np.ndarray) -> None:
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        self.resolution = max(RESOLUTION, float(np.max(hi - lo)) / (MAX_PIXELS - 16))
        pad = 6
        self.origin = lo - pad * self.resolution
        shape = np.ceil((hi - lo) / self.resolution).astype(int) + 2 * pad + 1
        index = np.floor((xy - self.origin) / self.resolution).astype(int)
        occupied = np.zeros((shape[1], shape[0]), dtype=bool)  # rows = y, columns = x
        occupied[index[:, 1], index[:, 0]] = True
        # the cloud holds roughly one pixel in three: close the gaps between samples
        occupied = ndimage.binary_closing(occupied, structure=np.ones((3, 3), bool), iterations=2)
        occupied = ndimage.binary_fill_holes(occupied)
        smooth = ndimage.gaussian_filter(occupied.astype(np.float64), NORMAL_BLUR)
        grad_y, grad_x = np.gradient(smooth)
        self.normal_x, self.normal_y = -grad_x, -grad_y  # occupancy falls outward
        self.occupied = occupied

    def normals(self, xy: np.ndarray) -> np.ndarray:
        """(M, 2) unit outward normals at world points ``xy`` (zero where the field vanishes)."""
        pixel = (xy - self.origin) / self.resolution - 0.5  # pixel centres at integer + 0.5
        coords = np.stack([pixel[:, 1], pixel[:, 0]])
        nx = ndimage.map_coordinates(self.normal_x, coords, order=1, mode="constant")
        ny = ndimage.map_coordinates(self.normal_y, coords, order=1, mode="constant")
        field = np.stack([nx, ny], axis=1)
        norm = np.linalg.norm(field, axis=1, keepdims=True)
        return np.where(norm > 1e-6, field / np.maximum(norm, 1e-12), 0.0)


# -- sampling ---------------------------------------------------------------------------------------
def mass_centre(xy: np.ndarray) -> np.ndarray:
    """An estimate of the tool's centre of mass in xy, from the cloud alone.

    Along the cloud's principal axis: the middle of its extent; across it: the mean. Tools are
    a heavy handle with light heads at or near one end, so the point mean (which weighs the
    visible area) leans toward the head; the middle of the long extent follows the handle
    (on the built-in test sets: median error 0.7-0.8 cm, against 1.2-2.5 cm for the mean).
    """
    xy = np.asarray(xy, dtype=np.float64)
    mean = xy.mean(axis=0)
    local = xy - mean
    _, vectors = np.linalg.eigh(local.T @ local)
    axis = vectors[:, -1]
    along = local @ axis
    return mean + axis * 0.5 * (along.max() + along.min())


def sample_grasps(points: np.ndarray, rng: np.random.Generator, count: int = 64, table_z: float = 0.0, *,
                  max_lever: float | None = MAX_LEVER) -> GraspCandidates:
    """Top-down antipodal grasp candidates from a world-frame tool cloud.

    Args:
        points: (N, 3) world-frame points of the tool alone (top surfaces, as seen from above).
        rng: the only source of randomness (seed points and headings); the same state gives the
            same candidates.
        count: the most candidates to return.
        table_z: height of the table top.
        max_lever: reject grasps whose estimated mass centre (:func:`mass_centre`) lies further
            than this from the grasp along the closing axis; ``None`` keeps them.

    Returns:
        Up to ``count`` candidates that passed every check, in sampling order (so a spatially
        uniform sample of the feasible grasps, not only the best ones); possibly none.

    Raises:
        ValueError: ``points`` is not a non-empty finite (N, 3) array, ``count`` is not a
            positive integer, or ``table_z`` / ``max_lever`` is not a finite / positive number.
        TypeError: ``rng`` is not a ``numpy.random.Generator``.
    """
    cloud = _as_cloud(points)
    count = _as_count(count)
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    table_z = float(table_z)
    if not np.isfinite(table_z):
        raise ValueError(f"table_z must be finite, got {table_z}")
    lever = np.inf if max_lever is None else float(max_lever)
    if not lever > 0:
        raise ValueError(f"max_lever must be positive or None, got {max_lever!r}")
    xy = cloud[:, :2]
    if len(cloud) < MIN_CONTACT_POINTS or float(np.max(np.ptp(xy, axis=0))) < MIN_WIDTH:
        return GraspCandidates.empty()  # a degenerate cloud (e.g. a failed spawn's zeros)
    footprint = _Footprint(xy)
    tree = cKDTree(xy)
    centre_of_mass = mass_centre(xy)
    n = len(cloud)
    k = min(NEIGHBOURS, n)
    per_round = max(PROPOSAL_FACTOR * count, MIN_PROPOSALS)
    found: list[dict[str, np.ndarray]] = []
    total = 0
    for _ in range(ROUNDS):
        seeds = rng.choice(n, size=per_round, replace=per_round > n)
        _, neighbours = tree.query(xy[seeds], k=k)
        neighbours = np.asarray(neighbours).reshape(per_round, k)
        local = xy[neighbours] - xy[neighbours].mean(axis=1, keepdims=True)
        cxx, cyy = np.mean(local[..., 0] ** 2, axis=1), np.mean(local[..., 1] ** 2, axis=1)
        cxy = np.mean(local[..., 0] * local[..., 1], axis=1)
        heading = 0.5 * np.arctan2(2 * cxy, cxx - cyy) + rng.normal(0.0, HEADING_JITTER, per_round)
        uniform = rng.random(per_round) < RANDOM_HEADING_SHARE
        heading = np.where(uniform, rng.uniform(-np.pi / 2, np.pi / 2, per_round), heading)
        # centring moves a seed at most MAX_WIDTH / 2 along the closing axis: skip the seeds
        # whose lever cannot come below the limit
        closing = np.stack([-np.sin(heading), np.cos(heading)], axis=1)
        reachable = np.abs(np.sum((centre_of_mass - xy[seeds]) * closing, axis=1)) <= lever + MAX_WIDTH / 2
        seeds, heading = seeds[reachable], heading[reachable]
        chunk = max(1, CHUNK_ENTRIES // n)
        for start in range(0, len(seeds), chunk):
            part = _evaluate(cloud, xy[seeds[start:start + chunk]], heading[start:start + chunk], table_z,
                             footprint, centre_of_mass, lever)
            found.append(part)
            total += len(part["poses"])
        if total >= count:
            break
    if total == 0:
        return GraspCandidates.empty()
    merged = {key: np.concatenate([f[key] for f in found])[:count] for key in found[0]}
    return GraspCandidates(**merged)


class _Rows:
    """Per-proposal reductions over (proposal, point) pairs sorted by proposal."""

    def __init__(self, rows: np.ndarray, count: int) -> None:
        self.rows = rows
        self.starts = np.searchsorted(rows, np.arange(count))
        self.empty = np.diff(np.append(self.starts, len(rows))) == 0
        self.safe = np.minimum(self.starts, max(len(rows) - 1, 0))

    def _reduce(self, ufunc, values: np.ndarray, mask: np.ndarray, identity: float) -> np.ndarray:
        if len(self.rows) == 0:
            return np.full(len(self.starts), identity)
        out = ufunc.reduceat(np.where(mask, values, identity), self.safe)
        out[self.empty] = identity
        return out

    def max(self, values: np.ndarray, mask: np.ndarray) -> np.ndarray:
        return self._reduce(np.maximum, values, mask, -np.inf)

    def min(self, values: np.ndarray, mask: np.ndarray) -> np.ndarray:
        return self._reduce(np.minimum, values, mask, np.inf)

    def count(self, mask: np.ndarray) -> np.ndarray:
        return np.bincount(self.rows[mask], minlength=len(self.starts))

    def any(self, mask: np.ndarray) -> np.ndarray:
        return self.count(mask) > 0

    def first(self, mask: np.ndarray) -> np.ndarray:
        """Per row, the pair index of the first pair where ``mask`` holds (-1 where none)."""
        out = np.full(len(self.starts), -1)
        hits = np.flatnonzero(mask)
        rows, first = np.unique(self.rows[hits], return_index=True)
        out[rows] = hits[first]
        return out


def _evaluate(cloud: np.ndarray, seeds: np.ndarray, heading: np.ndarray, table_z: float, footprint: _Footprint,
              centre_of_mass: np.ndarray, max_lever: float = np.inf,
              trace: dict | None = None) -> dict[str, np.ndarray]:
    """Centre, lift and check M proposals (seed xy, heading) against the cloud; the valid ones.

    ``trace``, when given, receives every proposal's intermediate values and the mask of each
    check (for diagnostics and tests).
    """
    m = len(seeds)
    cos, sin = np.cos(heading), np.sin(heading)
    z_floor = table_z + FINGERTIP_DEPTH + TABLE_CLEARANCE
    half = MAX_WIDTH / 2

    # the pairs (proposal, point) under the finger pads' band: all that the fingers can touch
    # (float32 halves the memory traffic of the one M x N pass; millimetres need no more)
    x, y = cloud[:, 0].astype(np.float32), cloud[:, 1].astype(np.float32)
    sx, sy = seeds[:, 0:1].astype(np.float32), seeds[:, 1:2].astype(np.float32)
    c32, s32 = cos[:, None].astype(np.float32), sin[:, None].astype(np.float32)
    dx, dy = x[None, :] - sx, y[None, :] - sy
    u_full = dx * c32 + dy * s32
    v_full = dy * c32 - dx * s32
    # further out than REACH along v, nothing can touch the fingers whatever the centring
    flat = np.flatnonzero(((np.abs(u_full) <= FINGER_HALF_LENGTH + SAFETY) & (np.abs(v_full) <= REACH)).ravel())
    rows, cols = np.divmod(flat, len(cloud))
    u = u_full.ravel()[flat].astype(np.float64)
    v0 = v_full.ravel()[flat].astype(np.float64)
    pairs = _Rows(rows, m)
    h = cloud[cols, 2]

    # settle the centre (a shift along the closing axis) and the height in a few rounds
    shift = np.zeros(m)
    top = pairs.max(h, np.abs(v0) <= 0.01)
    z = np.maximum(top - GRASP_DEPTH, z_floor)
    for _ in range(SETTLE_ROUNDS):
        v = v0 - shift[rows]
        inside = (h > (z - FINGERTIP_DEPTH - HEIGHT_TOLERANCE)[rows]) & (np.abs(v) <= half)
        lo, hi = pairs.min(v, inside), pairs.max(v, inside)
        ok = np.isfinite(lo)
        mid = np.where(ok, 0.5 * (np.where(ok, lo, 0.0) + np.where(ok, hi, 0.0)), 0.0)
        shift = shift + mid
        v = v0 - shift[rows]
        top = np.where(ok, pairs.max(h, np.abs(v) <= half), top)
        # the widest part of a round handle is at mid height: keep the fingertips below the
        # lowest of the outermost points on either side
        rim_lo = pairs.min(h, inside & (v <= (lo - mid + RIM_BAND)[rows]))
        rim_hi = pairs.min(h, inside & (v >= (hi - mid - RIM_BAND)[rows]))
        rim = np.where(ok, np.minimum(rim_lo, rim_hi), np.inf)
        z = np.maximum(np.minimum(top - GRASP_DEPTH, rim + CONTACT_MARGIN), z_floor)

    # the final frame: what the fingers touch at this height
    v = v0 - shift[rows]
    touched = h > (z - FINGERTIP_DEPTH - HEIGHT_TOLERANCE)[rows]
    inside = touched & (np.abs(v) <= half)
    lo, hi = pairs.min(v, inside), pairs.max(v, inside)
    width = hi - lo
    fingers = pairs.any(touched & (np.abs(v) > half) & (np.abs(v) <= FINGER_OUTER + SAFETY))
    valid = (np.isfinite(width) & (width >= MIN_WIDTH) & (width <= MAX_WIDTH)
             & (np.abs(0.5 * (lo + hi)) <= MAX_OFFSET)
             & (pairs.count(inside) >= MIN_CONTACT_POINTS) & ~fingers
             & (z - FINGERTIP_DEPTH >= table_z + TABLE_CLEARANCE - 1e-9))
    n_axis = np.stack([-sin, cos], axis=1)
    centre = seeds + shift[:, None] * n_axis
    offset_com = centre_of_mass - centre
    lever = np.abs(np.sum(offset_com * n_axis, axis=1))
    valid &= lever <= max_lever
    if trace is not None:
        trace.update(centre=centre, z=z, width=width, lever=lever, offset=0.5 * (lo + hi), fingers=fingers,
                     contact_points=pairs.count(inside), fit=valid.copy())

    # the hand body must clear every point under it; only points high enough can touch it
    high = np.flatnonzero(cloud[:, 2] > z_floor + HAND_CLEARANCE - HEIGHT_TOLERANCE)
    if len(high) and valid.any():
        d = cloud[None, high, :2] - centre[:, None, :]
        hu = d[..., 0] * cos[:, None] + d[..., 1] * sin[:, None]
        hv = -d[..., 0] * sin[:, None] + d[..., 1] * cos[:, None]
        hit = ((np.abs(hu) <= HAND_HALF_ALONG + SAFETY) & (np.abs(hv) <= HAND_HALF_ACROSS + SAFETY)
               & (cloud[None, high, 2] > (z + HAND_CLEARANCE - HEIGHT_TOLERANCE)[:, None]))
        valid &= ~hit.any(axis=1)
        if trace is not None:
            trace["hand"] = hit.any(axis=1)

    # antipodality: the footprint's outward normals where the material ends on either side, at
    # the first contacts and where the closing line and two lines beside it (across the pad)
    # leave the footprint. Several lines, because a corner seen through one point has the
    # diagonal normal of the rounded raster, but one of its two faces is then met off the line.
    first_lo = pairs.first(inside & (v == lo[rows]))
    first_hi = pairs.first(inside & (v == hi[rows]))
    valid &= (first_lo >= 0) & (first_hi >= 0)
    idx = np.flatnonzero(valid)
    if len(idx) == 0:
        return dict(GraspCandidates.empty().__dict__)
    axis, along_axis = n_axis[idx], np.stack([cos, sin], axis=1)[idx]
    step = 0.5 * footprint.resolution
    p_lo, p_hi = cloud[cols[first_lo[idx]], :2], cloud[cols[first_hi[idx]], :2]
    alignment = np.minimum(-np.sum(footprint.normals(p_lo - step * axis) * axis, axis=1),
                           np.sum(footprint.normals(p_hi + step * axis) * axis, axis=1))
    line_ends = {}
    for offset in LINE_OFFSETS:
        line = inside & (np.abs(u - offset) <= LINE_HALF_WIDTH)
        end_lo, end_hi = pairs.min(v, line)[idx], pairs.max(v, line)[idx]
        line_ends[offset] = end_lo, end_hi
        seen = np.isfinite(end_lo)
        base = centre[idx] + offset * along_axis
        at_lo = base + np.where(seen, end_lo, 0.0)[:, None] * axis - step * axis
        at_hi = base + np.where(seen, end_hi, 0.0)[:, None] * axis + step * axis
        cos_line = np.minimum(-np.sum(footprint.normals(at_lo) * axis, axis=1),
                              np.sum(footprint.normals(at_hi) * axis, axis=1))
        alignment = np.where(seen, np.minimum(alignment, cos_line), alignment)
    keep = alignment >= np.cos(FRICTION_CONE)
    if trace is not None:
        trace["alignment"] = np.full(m, np.nan)
        trace["alignment"][idx] = alignment
    idx, alignment, p_lo, p_hi = idx[keep], alignment[keep], p_lo[keep], p_hi[keep]
    if len(idx) == 0:
        return dict(GraspCandidates.empty().__dict__)

    # quality: antipodal alignment, centring, closeness to the mass centre
    align_score = (alignment - np.cos(FRICTION_CONE)) / (1 - np.cos(FRICTION_CONE))
    line_lo, line_hi = (end[keep] for end in line_ends[0.0])
    span = line_hi - line_lo
    has_line = np.isfinite(span) & (span > 0)
    symmetric = np.where(has_line, 1 - np.abs(line_lo + line_hi) / np.where(has_line, span, 1.0), 0.5)
    covered = (np.minimum(pairs.max(u, inside)[idx], FINGER_HALF_LENGTH)
               - np.maximum(pairs.min(u, inside)[idx], -FINGER_HALF_LENGTH)) / (2 * FINGER_HALF_LENGTH)
    centring = np.clip(symmetric, 0, 1) * np.clip(covered, 0, 1)
    along = np.sum(offset_com[idx] * np.stack([cos, sin], axis=1)[idx], axis=1)
    com_score = np.exp(-0.5 * ((along / COM_SCALE[0]) ** 2 + (lever[idx] / COM_SCALE[1]) ** 2))
    w = WEIGHTS
    quality = np.clip(w[0] * align_score + w[1] * centring + w[2] * com_score, 0.0, 1.0)
    poses = np.column_stack([centre[idx], z[idx], heading[idx]])
    return {"poses": poses, "quality": quality, "widths": width[idx], "alignment": alignment,
            "levers": lever[idx], "contacts": np.stack([p_lo, p_hi], axis=1)}


# -- selection --------------------------------------------------------------------------------------
TIE_DISTANCE = 0.005


def select_grasp(candidates: GraspCandidates, keypoint_xyz: np.ndarray) -> tuple[np.ndarray, int]:
    """The candidate nearest (in xy) to a predicted grasp keypoint.

    Candidates within :data:`TIE_DISTANCE` of the nearest distance tie; the tie goes to the
    highest quality (then to the earliest sampled).

    Returns:
        (pose (4,) copy of ``candidates.poses[index]``, index).

    Raises:
        NoGraspError: there are no candidates.
        ValueError: the keypoint is not 2 or 3 finite numbers.
    """
    try:
        key = np.asarray(keypoint_xyz, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as err:
        raise ValueError(f"keypoint_xyz must be 2 or 3 numbers ({err})") from None
    if key.shape not in ((2,), (3,)) or not np.all(np.isfinite(key)):
        raise ValueError(f"keypoint_xyz must be 2 or 3 finite numbers, got {np.asarray(keypoint_xyz).tolist()}")
    if len(candidates) == 0:
        raise NoGraspError("no grasp candidates to select from: the cloud offers no top-down grasp "
                           "that fits the gripper")
    distance = np.linalg.norm(candidates.poses[:, :2] - key[:2], axis=1)
    tied = np.flatnonzero(distance <= distance.min() + TIE_DISTANCE)
    index = int(tied[np.argmax(candidates.quality[tied])])
    return candidates.poses[index].copy(), index
