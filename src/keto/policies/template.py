"""The Template baseline (the paper's Sec. V-B): copy the keypoints of the nearest training tool.

A library holds successful training trials: each trial's cloud (subsampled) and the keypoint
triple that worked. For a test cloud the policy finds the template with the smallest symmetric
Chamfer distance after a rigid planar alignment, and carries that template's keypoints over
with the same transform: rotated about the template's centroid, moved onto the test cloud's
centroid. The grasp yaw turns with the rotation. Grasp selection and the action QP are the
shared :class:`~keto.policies.base.KeypointPolicy` path, as for every keypoint policy.

**Why a yaw search.** The authors' matcher (``docs/design-notes.md`` section 7) only subtracts the
two centroids. Every tool, in training and at test time alike, lies on the table at a yaw drawn
uniformly from the circle, and the Chamfer distance between two unrotated clouds is dominated by
how far apart their orientations are: a 20 cm hammer turned by 90 degrees is several centimetres
away from itself. Without a rotation search the nearest template is therefore mostly the one
that happens to lie at the same angle, whatever its shape, and its keypoints, copied without a
rotation, land beside the test tool. Searching over yaw makes the match (and the transfer)
invariant to how the tool lies, so the baseline measures what template matching can do, not
the luck of the spawn angle. ``search_yaw=False`` gives the authors' centroid-only matcher.

**Speed.** One query compares the test cloud with every template at every candidate yaw
(36 by default: 600 templates x 36 angles). That is done in two stages:

1. *Coarse*, vectorised over templates and angles, in the plane: each template's nearest-point
   distance field is precomputed on a grid (5 mm cells, Euclidean distance transform), as are
   the grid cells of a 128-point subsample of the template turned by every candidate yaw. A
   query costs one distance field of its own, 36 turned copies of a 128-point subsample, and two
   gathers: the query's points looked up in every template's field, and every template's turned
   points looked up in the query's field; the two means give a planar symmetric Chamfer
   distance for every (template, yaw) pair.
2. *Exact*, for the few best templates only: the 3-D symmetric Chamfer distance with scipy
   ``cKDTree`` nearest neighbours (the template's stored 256 points against the query), refined
   around the coarse yaw (a small grid, then a bounded Brent search), so the transferred
   keypoints are not off by the grid's half step.

``mirror=True`` also matches every template's mirror image (a tool whose head sticks out to
the other side); its keypoints are then mirrored as well. It doubles the search and is off by
default: tools are never turned over on the table.

The Chamfer distance here is the mean of the two directed mean nearest-neighbour distances
(m). Heights are kept as they are (every cloud lies on the same table); only x and y are centred.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from scipy.ndimage import distance_transform_edt
from scipy.optimize import minimize_scalar
from scipy.spatial import cKDTree

from keto.errors import KetoError
from keto.formats import check_format
from keto.keypoints import Keypoints
from keto.policies.base import KeypointPolicy, explored_rank
from keto.policies.heuristic import validate_cloud

FORMAT = "keto-templates"
FORMAT_VERSION = 1
#: points kept per template (a random subset of the training cloud)
POINTS_PER_TEMPLATE = 256
#: query points used by the exact (k-d tree) stage for the query -> template direction
EXACT_QUERY_POINTS = 256
#: points per cloud in the coarse planar stage
COARSE_POINTS = 128
#: candidate yaws of the coarse search (10 degree steps)
YAW_STEPS = 36
#: templates re-scored exactly after the coarse stage
RERANK = 6
#: of those, how many get the continuous yaw refinement
REFINE = 2
#: coarse distance-field cell (m)
CELL = 0.005
#: distance-field margin beyond the largest template (m)
MARGIN = 0.02
#: the grasp-yaw estimate's neighbourhood when a trial comes without its grasp yaw (m)
AXIS_RADIUS = 0.04
MIN_POINTS = 12
#: the arrays of a saved library
LIBRARY_ARRAYS = ("points", "centroids", "keypoints", "grasp_yaw", "tools", "meta")


# ----------------------------------------------------------------------------------- geometry

def _rot(theta: float | np.ndarray) -> np.ndarray:
    """(..., 2, 2) rotation matrices R(theta)."""
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    """The symmetric Chamfer distance between two (N, D) clouds: the mean of the two directed
    mean nearest-neighbour distances (in the clouds' unit). Zero for identical clouds."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1] or len(a) == 0 or len(b) == 0:
        raise ValueError(f"chamfer needs two non-empty (N, D) clouds, got {a.shape} and {b.shape}")
    return 0.5 * float(cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean())


def _grasp_axis(points: np.ndarray, centre: np.ndarray, radius: float = AXIS_RADIUS) -> float:
    """The yaw of the cloud's main axis near ``centre`` (the learned policy's stand-in grasp yaw)."""
    near = points[np.linalg.norm(points[:, :2] - centre[:2], axis=1) < radius, :2]
    if len(near) < 5:
        near = points[:, :2]
    rel = near - near.mean(axis=0)
    _, vecs = np.linalg.eigh(rel.T @ rel)
    return float(np.arctan2(vecs[1, -1], vecs[0, -1]))


@lru_cache(maxsize=16)
def _query_order(n: int) -> np.ndarray:
    """A fixed shuffle of a query's point indices: the query subsamples do not use the policy's
    generator, so the same cloud always matches the same template."""
    order = np.random.default_rng(0).permutation(n)
    order.setflags(write=False)
    return order


# ------------------------------------------------------------------------------------ library

@dataclass(frozen=True, eq=False)
class TemplateLibrary:
    """Successful trials as templates, in the world frame of their own episode.

    Attributes:
        points: (T, P, 3) float32, each template's subsampled cloud.
        centroids: (T, 3) float64, the mean of each template's full cloud.
        keypoints: (T, 3, 3) float64, rows grasp, function and effect point.
        grasp_yaw: (T,) float64, the grasp yaw of the trial (rad).
        tools: (T,) str, tool names ("" when unknown).
        meta: JSON-able facts (task, sources, counts).
    """

    points: np.ndarray
    centroids: np.ndarray
    keypoints: np.ndarray
    grasp_yaw: np.ndarray
    tools: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        points = np.asarray(self.points, dtype=np.float32)
        if points.ndim != 3 or points.shape[2] != 3 or len(points) == 0 or points.shape[1] < MIN_POINTS:
            raise KetoError(f"template clouds must have shape (T >= 1, P >= {MIN_POINTS}, 3), got {points.shape}")
        t = len(points)
        arrays = {"centroids": (np.float64, (t, 3)), "keypoints": (np.float64, (t, 3, 3)),
                  "grasp_yaw": (np.float64, (t,))}
        for name, (dtype, shape) in arrays.items():
            value = np.asarray(getattr(self, name), dtype=dtype)
            if value.shape != shape:
                raise KetoError(f"template {name} must have shape {shape}, got {value.shape}")
            object.__setattr__(self, name, value)
        for name in ("points", "centroids", "keypoints", "grasp_yaw"):
            value = points if name == "points" else getattr(self, name)
            if not np.all(np.isfinite(value)):
                raise KetoError(f"template {name} contain NaN or infinite values")
        tools = np.asarray(self.tools, dtype=str)
        if tools.shape != (t,):
            raise KetoError(f"template tools must have shape ({t},), got {tools.shape}")
        try:
            meta = json.loads(json.dumps({"format": FORMAT, "format_version": FORMAT_VERSION, **dict(self.meta)}))
        except (TypeError, ValueError) as err:
            raise KetoError(f"template metadata is not JSON-able: {err}") from None
        object.__setattr__(self, "points", points)
        object.__setattr__(self, "tools", tools)
        object.__setattr__(self, "meta", meta)

    def __len__(self) -> int:
        return len(self.points)

    @property
    def digest(self) -> str:
        """A short content hash (the policy's version)."""
        h = hashlib.sha1()
        for a in (self.points, self.centroids, self.keypoints, self.grasp_yaw):
            h.update(np.ascontiguousarray(a).tobytes())
        return h.hexdigest()[:12]

    # -- construction -----------------------------------------------------------------------------
    @staticmethod
    def from_arrays(points: np.ndarray, keypoints: np.ndarray, success: np.ndarray, *,
                    grasp_yaw: np.ndarray | None = None, tools: Sequence[str] | None = None,
                    max_templates: int | None = None, rng: np.random.Generator | int | None = None,
                    points_per_template: int = POINTS_PER_TEMPLATE,
                    meta: dict[str, Any] | None = None) -> TemplateLibrary:
        """Templates from stacked trials: ``points`` (N, P, 3), ``keypoints`` (N, 3, 3) world-frame
        rows grasp/function/effect, ``success`` (N,). Only successes become templates; with more
        than ``max_templates`` of them a random subset is kept. ``grasp_yaw`` (N,) defaults to the
        cloud's main axis at the grasp point. ``rng`` (a generator or a seed; default seed 0)
        draws the subsets, so it fixes the library."""
        points = np.asarray(points)
        keypoints = np.asarray(keypoints)
        success = np.asarray(success)
        if points.ndim != 3 or points.shape[2] != 3 or points.shape[1] < MIN_POINTS:
            raise KetoError(f"trial clouds must have shape (N, P >= {MIN_POINTS}, 3), got {points.shape}")
        n = len(points)
        if keypoints.shape != (n, 3, 3):
            raise KetoError(f"trial keypoints must have shape ({n}, 3, 3), got {keypoints.shape}")
        if success.shape != (n,):
            raise KetoError(f"trial success must have shape ({n},), got {success.shape}")
        if grasp_yaw is not None and np.shape(grasp_yaw) != (n,):
            raise KetoError(f"trial grasp_yaw must have shape ({n},), got {np.shape(grasp_yaw)}")
        if tools is not None and len(tools) != n:
            raise KetoError(f"trial tools must have {n} names, got {len(tools)}")
        if max_templates is not None and max_templates < 1:
            raise KetoError(f"max_templates must be at least 1, got {max_templates}")
        if points_per_template < MIN_POINTS:
            raise KetoError(f"points_per_template must be at least {MIN_POINTS}, got {points_per_template}")
        chosen = np.flatnonzero(success.astype(bool))
        if len(chosen) == 0:
            raise KetoError(f"no successful trials among {n} to build templates from")
        bad = [int(i) for i in chosen if not (np.all(np.isfinite(points[i])) and np.all(np.isfinite(keypoints[i])))]
        if bad:
            raise KetoError(f"successful trial {bad[0]} has NaN or infinite values in its cloud or keypoints")
        rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(0 if rng is None else rng)
        if max_templates is not None and len(chosen) > max_templates:
            chosen = np.sort(rng.choice(chosen, size=max_templates, replace=False))
        p = points.shape[1]
        keep = min(p, points_per_template)
        clouds = np.empty((len(chosen), keep, 3), dtype=np.float32)
        centroids = np.empty((len(chosen), 3))
        yaws = np.empty(len(chosen))
        for row, i in enumerate(chosen):
            cloud = points[i].astype(np.float64)
            centroids[row] = cloud.mean(axis=0)
            clouds[row] = cloud[rng.choice(p, size=keep, replace=False)]
            yaws[row] = float(grasp_yaw[i]) if grasp_yaw is not None else _grasp_axis(cloud, keypoints[i, 0])
        names = np.asarray([str(tools[i]) for i in chosen] if tools is not None else [""] * len(chosen), dtype=str)
        info = {"trials": int(n),
                "successes": int(success.astype(bool).sum()), "templates": int(len(chosen)),
                "points_per_template": int(keep), **(meta or {})}
        return TemplateLibrary(clouds, centroids, keypoints[chosen].astype(np.float64), yaws, names, info)

    @staticmethod
    def from_datasets(folders: Iterable[str | os.PathLike[str]], *, max_templates: int | None = None,
                      rng: np.random.Generator | int | None = None,
                      points_per_template: int = POINTS_PER_TEMPLATE) -> TemplateLibrary:
        """Templates from the successful trials of :mod:`keto.data` dataset folders (all of one task)."""
        from keto.data.store import stack_arrays

        folders = [Path(f) for f in folders]
        fields = ("points", "keypoints", "success", "grasp", "tool", "task")
        stacked, episodes = stack_arrays(folders, fields)
        tasks = sorted(set(stacked["task"].tolist()))
        if len(tasks) != 1:
            raise KetoError(f"template datasets mix tasks {', '.join(tasks)}; use one task's datasets")
        return TemplateLibrary.from_arrays(
            stacked["points"], stacked["keypoints"], stacked["success"], grasp_yaw=stacked["grasp"][:, 3],
            tools=stacked["tool"].tolist(), max_templates=max_templates, rng=rng,
            points_per_template=points_per_template,
            # the episode count per source tells a library of a dataset that has grown since
            meta={"task": tasks[0], "sources": [str(f) for f in folders], "episodes": episodes})

    @staticmethod
    def open(path: str | os.PathLike[str], **kwargs: Any) -> TemplateLibrary:
        """A saved library (``.npz``), a dataset folder, or a folder of dataset folders (such as a
        self-supervised run's ``data/``); ``kwargs`` go to :meth:`from_datasets`."""
        path = Path(path)
        if path.is_file():
            return TemplateLibrary.load(path)
        if (path / "dataset.json").is_file():
            return TemplateLibrary.from_datasets([path], **kwargs)
        if path.is_dir():
            folders = sorted(p for p in path.iterdir() if (p / "dataset.json").is_file())
            if folders:
                return TemplateLibrary.from_datasets(folders, **kwargs)
            raise KetoError(f"{path} holds no keto dataset folders")
        raise KetoError(f"no template library at {path}")

    # -- files ------------------------------------------------------------------------------------
    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the library as a compressed ``.npz`` (no pickled objects), atomically."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        try:
            with open(tmp, "wb") as f:
                np.savez_compressed(f, points=self.points, centroids=self.centroids, keypoints=self.keypoints,
                                    grasp_yaw=self.grasp_yaw, tools=self.tools, meta=np.array(json.dumps(self.meta)))
            os.replace(tmp, path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        return path

    @staticmethod
    def load(path: str | os.PathLike[str]) -> TemplateLibrary:
        """A library written by :meth:`save`."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {name: data[name] for name in LIBRARY_ARRAYS}
        except FileNotFoundError:
            raise KetoError(f"no template library at {path}") from None
        except (OSError, ValueError, KeyError, EOFError) as err:
            reason = str(err).splitlines()[0] if str(err) else type(err).__name__
            raise KetoError(f"{path} is not a template library: {reason}") from None
        try:
            meta = json.loads(str(arrays.pop("meta")))
        except ValueError:
            raise KetoError(f"{path} has unreadable template metadata") from None
        check_format(meta, FORMAT, FORMAT_VERSION, str(path), "keto template library")
        return TemplateLibrary(meta=meta, **arrays)


# ------------------------------------------------------------------------------------ matching

@dataclass(frozen=True)
class Match:
    """A template aligned to a query: query = R(yaw) @ M @ (template - source) + target in x, y
    (M mirrors y when ``mirrored``); z is unchanged."""

    index: int
    yaw: float
    mirrored: bool
    distance: float  # symmetric Chamfer distance after the alignment (m)
    source: np.ndarray  # (2,) template centroid
    target: np.ndarray  # (2,) query centroid

    def apply(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) template-frame world points to the query's world frame."""
        points = np.asarray(points, dtype=np.float64)
        xy = points[..., :2] - self.source
        if self.mirrored:
            xy = xy * np.array([1.0, -1.0])
        xy = xy @ _rot(self.yaw).T + self.target
        return np.concatenate([xy, points[..., 2:3]], axis=-1)

    def apply_yaw(self, yaw: float) -> float:
        """A template heading (rad) in the query's frame, wrapped to [-pi, pi)."""
        turned = (-yaw if self.mirrored else yaw) + self.yaw
        return float((turned + np.pi) % (2 * np.pi) - np.pi)


class TemplateMatcher:
    """The nearest template of a library for a query cloud (see the module docstring).

    Args:
        library: the templates.
        search_yaw: search over ``yaw_steps`` rotations (False: centroids only, the authors' way).
        yaw_steps: candidate yaws of the coarse stage, evenly spaced over the circle.
        mirror: also match each template's mirror image.
        coarse_points: points per cloud in the coarse stage.
        rerank: templates re-scored with the exact distance.
        cell: coarse distance-field cell (m).
    """

    def __init__(self, library: TemplateLibrary, *, search_yaw: bool = True, yaw_steps: int = YAW_STEPS,
                 mirror: bool = False, coarse_points: int = COARSE_POINTS, rerank: int = RERANK,
                 cell: float = CELL) -> None:
        if yaw_steps < 1 or coarse_points < 1 or rerank < 1 or not cell > 0:
            raise KetoError("yaw_steps, coarse_points and rerank must be at least 1 and cell positive")
        self.library = library
        self.search_yaw = search_yaw
        self.angles = 2 * np.pi * np.arange(yaw_steps) / yaw_steps if search_yaw else np.zeros(1)
        self.step = 2 * np.pi / yaw_steps if search_yaw else 0.0
        self.rerank = rerank
        self.cell = cell
        t = len(library)
        centred = library.points.astype(np.float64)
        centred[..., :2] -= library.centroids[:, None, :2]
        self.variant_index = np.concatenate([np.arange(t)] * (2 if mirror else 1))
        self.variant_mirrored = np.repeat([False, True], t)[: len(self.variant_index)]
        if mirror:
            centred = np.concatenate([centred, centred * np.array([1.0, -1.0, 1.0])])
        self._clouds = centred  # (V, P, 3)
        self._trees = [cKDTree(c) for c in centred]
        radius = float(np.linalg.norm(centred[..., :2], axis=-1).max())
        self._n = int(np.ceil(2 * (radius + MARGIN) / cell))
        self._half = self._n * cell / 2
        v = len(centred)
        fields = np.empty((v, self._n * self._n), dtype=np.float32)
        for i in range(v):
            fields[i] = self._field(centred[i, :, :2]).ravel()
        self._fields = fields
        self._coarse = min(coarse_points, centred.shape[1])
        sub = centred[:, : self._coarse, :2]  # the stored points are in random order already
        turned = np.einsum("kab,vtb->vkta", _rot(self.angles), sub)  # (V, K, T, 2)
        self._template_cells = self._cells(turned)[0]

    def __len__(self) -> int:
        return len(self._clouds)

    # -- grid -------------------------------------------------------------------------------------
    def _cells(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flat grid cell of every (..., 2) point (clamped to the grid) and its distance beyond it."""
        n, h, half = self._n, self.cell, self._half
        ij = np.floor((xy + half) / h).astype(np.intp)
        np.clip(ij, 0, n - 1, out=ij)
        outside = np.linalg.norm(np.maximum(np.abs(xy) - half, 0.0), axis=-1)
        return ij[..., 0] * n + ij[..., 1], outside

    def _field(self, xy: np.ndarray) -> np.ndarray:
        """(n, n) distance (m) from each cell centre to the nearest occupied cell of ``xy``."""
        n = self._n
        cells, outside = self._cells(xy)
        empty = np.ones(n * n, dtype=bool)
        empty[cells[outside == 0]] = False
        if empty.all():  # nothing of this cloud falls on the grid
            return np.full((n, n), 2 * self._half, dtype=np.float32)
        return distance_transform_edt(empty.reshape(n, n), sampling=self.cell).astype(np.float32)

    # -- search -----------------------------------------------------------------------------------
    def coarse(self, points: np.ndarray) -> np.ndarray:
        """(V, K) planar Chamfer distances of every template variant at every candidate yaw to the
        (validated) query cloud ``points``."""
        xy = points[:, :2] - points[:, :2].mean(axis=0)
        query_field = self._field(xy).ravel()
        sub = xy[_query_order(len(xy))[: self._coarse]]
        back = np.einsum("kba,tb->kta", _rot(self.angles), sub)  # R(-yaw) q: the query in the template frame
        cells, outside = self._cells(back)  # (K, M)
        k, m = cells.shape
        to_template = np.take(self._fields, cells.ravel(), axis=1).reshape(len(self), k, m).mean(axis=-1)
        to_template += outside.mean(axis=-1)
        to_query = query_field[self._template_cells].mean(axis=-1)
        return 0.5 * (to_template + to_query)

    def _exact(self, variant: int, yaws: np.ndarray, query: np.ndarray, query_tree: cKDTree,
               query_sub: np.ndarray) -> np.ndarray:
        """Exact 3-D symmetric Chamfer distances of one template variant at each of ``yaws``."""
        cloud = self._clouds[variant]
        rot = _rot(np.asarray(yaws, dtype=np.float64))  # (L, 2, 2)
        turned = np.einsum("lab,pb->lpa", rot, cloud[:, :2])
        z = np.broadcast_to(cloud[:, 2], turned.shape[:2])[..., None]
        to_query = query_tree.query(np.concatenate([turned, z], -1).reshape(-1, 3))[0].reshape(len(rot), -1)
        back = np.einsum("lba,pb->lpa", rot, query_sub[:, :2])
        zq = np.broadcast_to(query_sub[:, 2], back.shape[:2])[..., None]
        to_template = self._trees[variant].query(np.concatenate([back, zq], -1).reshape(-1, 3))[0]
        return 0.5 * (to_query.mean(axis=-1) + to_template.reshape(len(rot), -1).mean(axis=-1))

    def match(self, points: np.ndarray) -> Match:
        """The best template for a query cloud (N, 3)."""
        return self.ranked(points)[0]

    def ranked(self, points: np.ndarray) -> list[Match]:
        """The ``rerank`` nearest templates for a query cloud (N, 3), nearest first (the first is
        :meth:`match`'s)."""
        points = validate_cloud(points)
        target = points[:, :2].mean(axis=0)
        query = points.copy()
        query[:, :2] -= target
        scores = self.coarse(points)
        best_k = scores.argmin(axis=1)
        best = scores[np.arange(len(scores)), best_k]
        candidates = np.argsort(best, kind="stable")[: self.rerank]
        query_tree = cKDTree(query)
        query_sub = query[_query_order(len(query))[:EXACT_QUERY_POINTS]]
        results: list[tuple[float, float, int]] = []  # (distance, yaw, variant)
        offsets = self.step * np.array([-0.5, -0.25, 0.0, 0.25, 0.5])
        for v in candidates:
            if self.search_yaw:
                yaws = self.angles[best_k[v]] + offsets
                d = self._exact(int(v), yaws, query, query_tree, query_sub)
                i = int(np.argmin(d))
                results.append((float(d[i]), float(yaws[i]), int(v)))
            else:
                results.append((float(self._exact(int(v), np.zeros(1), query, query_tree, query_sub)[0]), 0.0, int(v)))
        results.sort()
        if self.search_yaw:
            refined = []
            for d0, yaw0, v in results[:REFINE]:
                span = self.step * 0.25
                res = minimize_scalar(lambda a, v=v: float(self._exact(v, np.array([a]), query, query_tree, query_sub)[0]),
                                      bounds=(yaw0 - span, yaw0 + span), method="bounded",
                                      options={"xatol": np.radians(0.05)})
                refined.append((float(res.fun), float(res.x), v) if res.fun < d0 else (d0, yaw0, v))
            # refining only lowers a distance, so the list stays sorted
            results = sorted(refined) + results[REFINE:]
        return [Match(int(self.variant_index[v]), float((yaw + np.pi) % (2 * np.pi) - np.pi),
                      bool(self.variant_mirrored[v]), distance, self.library.centroids[int(self.variant_index[v]), :2].copy(),
                      target.copy())
                for distance, yaw, v in results]


# ------------------------------------------------------------------------------------- policy

class TemplatePolicy(KeypointPolicy):
    """Keypoints copied from the nearest successful training trial.

    Args:
        task: task name; must match the library's task when it records one.
        library: a :class:`TemplateLibrary`, or a path for :meth:`TemplateLibrary.open`.
        search_yaw, yaw_steps, mirror, rerank: see :class:`TemplateMatcher`.
        explore: probability of copying a template drawn from the better half of the ``rerank``
            nearest instead of the nearest (:func:`~keto.policies.base.explored_rank`, the learned
            policies' rule), so the trials Template collects for itself also label other templates.
    """

    name = "template"

    def __init__(self, task: str, library: TemplateLibrary | str | os.PathLike[str], *, search_yaw: bool = True,
                 yaw_steps: int = YAW_STEPS, mirror: bool = False, rerank: int = RERANK,
                 explore: float = 0.0) -> None:
        from keto.tasks import TASKS

        if task not in TASKS:
            raise KetoError(f"unknown task {task!r} (expected one of {', '.join(TASKS)})")
        library = library if isinstance(library, TemplateLibrary) else TemplateLibrary.open(library)
        recorded = library.meta.get("task")
        if recorded is not None and recorded != task:
            raise KetoError(f"the template library holds {recorded} trials, not {task}")
        self.task = task
        self.library = library
        self.matcher = TemplateMatcher(library, search_yaw=search_yaw, yaw_steps=yaw_steps, mirror=mirror,
                                       rerank=rerank)
        self.version = library.digest
        self.explore = explore
        self.last_match: Match | None = None

    def match(self, points: np.ndarray) -> Match:
        return self.matcher.match(points)

    def keypoints(self, obs, rng, privileged=None) -> Keypoints:
        if self.explore > 0:
            ranked = self.matcher.ranked(obs["points"])
            m = ranked[explored_rank(len(ranked), self.explore, rng)]
        else:
            m = self.match(obs["points"])
        self.last_match = m
        g, f, e = m.apply(self.library.keypoints[m.index])
        return Keypoints(g, m.apply_yaw(float(self.library.grasp_yaw[m.index])), f, e)
