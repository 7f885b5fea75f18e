"""Creating tools (Sec. V-D, Fig. 9): compose random parts around desired keypoints.

The inverse of keypoint prediction. Given desired keypoints (grasp point, function point and
effect direction, in a tool frame) and ``P >= 2`` parts drawn from the tool generator's part
distribution (a handle, a head, then spurs: :func:`draw_parts`), each part gets a planar pose
(x, y, yaw) and the poses are found by gradient ascent, through the task's keypoint evaluator
(:class:`keto.models.networks.KeypointEvaluator`), on

    J = logit(cloud, keypoints) - w_c * contact - w_o * overlap - w_s * surface

* ``logit`` is the evaluator's score of the desired keypoints on the *composed cloud*: every
  part's top-visible surface is sampled once, at rest (faces seen from above, each weighted by
  its projected area, so the density per square metre of footprint matches the top-down
  camera's), then moved rigidly by its pose and concatenated. Points of a part hidden under a
  taller part are left out (recomputed at every step, not differentiated), and 256 of the rest
  are drawn afresh at every step, as the policy draws them from the camera's cloud: the
  optimum must hold for any subsample, not for one lucky set of points. The cloud and the
  keypoints go through the *same* canonical frame the networks were trained in
  (:mod:`keto.models.frame`), computed differentiably (centroid, principal axis in closed form;
  the axis sign is a discrete choice and carries no gradient). Fed the raw composed cloud, the
  evaluator would see clouds off-centre and turned, which it never saw in training.
* ``contact``: every part after the first must overlap an earlier one, its footprint at least
  :attr:`ToolGenConfig.contact_depth` deep inside the other's footprint (a squared hinge on the
  deepest common point, footprints being convex polygons with exact signed distances). The
  authors penalise the squared distance between the nearest points of two parts; touching is
  not enough here, because the composition becomes one rigid body and resting parts that only
  graze in the plane need not touch in 3-D.
* ``overlap`` (non-penetration): at most :attr:`ToolGenConfig.max_inside` of either part of a
  pair may lie inside the other's footprint, so a part cannot vanish into another and leave a
  one-part tool whose "composition" is meaningless.
* ``surface``: the grasp point and the function point must lie on the tool (planar distance to
  the nearest surface point, a squared hinge past 3 mm): a keypoint in the air scores
  nothing in the world.

All terms are in network units (0.1 m) and the weights are such that 1 cm of violation costs
2-4 logits. The optimiser is Adam with separate step sizes for translation and yaw (the
authors used 3x larger steps for yaw), run for ``steps`` iterations on ``restarts`` random
initialisations at once (one batched evaluator call per step; every part starts centred at a
random point between the grasp and the function point, jittered by 2 cm and turned at
random). The restart with the best final objective, scored on fixed subsamples, wins; its
score before and after is recorded.

Going past the paper, every composition becomes a real :class:`~keto.tools.model.Tool` (the
parts at their poses, resting on z = 0), checked to be one connected solid (the 3-D parts
pairwise overlap: a linear programme finds the largest ball inside both convex parts), exported as a
URDF folder and used in simulation by the KETO policy, which observes it with the camera and
predicts its own keypoints. The control is the *same parts* in a random composition (random
yaws, each part attached at a random interior point of a random earlier part), evaluated
with the same episode seeds.

Run folder (``keto toolgen ... --out DIR``)::

    DIR/toolgen.json          the configuration (a rerun with the same one resumes)
    DIR/tools/gen-XXXX/       generated tools, URDF folders (keto.tools.export)
    DIR/random/rand-XXXX/     the control compositions of the same parts
    DIR/png/gen-XXXX.png      parts before / after, the desired keypoints, the score
    DIR/records/gen-XXXX.json per tool: parts, poses, scores, checks (written last, so a tool
                              with a record is complete)
    DIR/episodes.jsonl        one line per finished episode (appended, flushed)
    DIR/summary.json          per tool and totals with Wilson intervals; DIR/montage.png

Randomness: tool ``k`` is a pure function of (seed, k): its parts, its optimisation and its
control each draw from their own ``numpy.random.Generator`` (:func:`tool_rng`), and the
optimisation's seeds the torch generator that draws the subsamples, so the same seed gives the
same tools, in any order and after a resume, and the control does not move when the optimiser's
settings do.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.optimize import linprog
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from keto.errors import KetoError
from keto.models.frame import SCALE
from keto.models.generator import EFFECT_LENGTH
from keto.stats import wilson_interval
from keto.tools.model import Part, Tool

#: parts' length ranges (m) by position in the part list: the generator's handle, head and spur
#: ranges (``keto.tools.generator``); masses likewise
HANDLE_LENGTH, HEAD_LENGTH, SPUR_LENGTH = (0.20, 0.30), (0.06, 0.20), (0.05, 0.12)
HANDLE_MASS, HEAD_MASS = (0.2, 0.4), (0.04, 0.08)
KEYPOINT_HEIGHT = 0.02  # m: the height KETO's own keypoints sit at on these 2-4 cm thick parts
DENSE_POINTS = 1024  # points of a composed cloud before the subsample (the camera gives 1024)
MAX_COUNT = 9999  # tool names gen-0000 ... gen-9999 sort in index order
CONNECTED_DEPTH = 0.001  # m: two parts count as joined when a 1 mm ball fits inside both


# ------------------------------------------------------------------------------------ keypoints

@dataclass(frozen=True)
class DesiredKeypoints:
    """Keypoints in the tool frame (m): grasp and function points, and a planar effect direction.

    The tool frame is the frame the parts are composed in (z up, the table at z = 0); only the
    keypoints' positions relative to each other and to the parts matter, since the evaluator sees
    everything in the cloud's canonical frame.
    """

    grasp: tuple[float, float, float]
    function: tuple[float, float, float]
    effect: tuple[float, float]

    def __post_init__(self) -> None:
        for name, value, size in (("grasp", self.grasp, 3), ("function", self.function, 3), ("effect", self.effect, 2)):
            if len(value) != size or not all(math.isfinite(v) for v in value):
                raise KetoError(f"keypoints: {name} must be {size} finite numbers, got {list(value)}")
        if math.hypot(*self.effect) < 1e-9:
            raise KetoError("keypoints: effect must be a non-zero direction")
        if math.dist(self.grasp[:2], self.function[:2]) < 1e-3:
            raise KetoError("keypoints: grasp and function points must be at least 1 mm apart in the plane")

    @property
    def direction(self) -> np.ndarray:
        e = np.asarray(self.effect, dtype=np.float64)
        return e / np.linalg.norm(e)

    def as_array(self) -> np.ndarray:
        """(3, 3) rows grasp, function and effect point (function + 5 cm along the effect), as the
        policies write keypoints."""
        g, f = np.asarray(self.grasp, dtype=np.float64), np.asarray(self.function, dtype=np.float64)
        return np.stack([g, f, f + EFFECT_LENGTH * np.append(self.direction, 0.0)])

    def to_dict(self) -> dict[str, list[float]]:
        return {"grasp": list(self.grasp), "function": list(self.function), "effect": list(self.effect)}


#: per-task defaults, from the shipped KETO models' own best keypoints on the first 20
#: test/hammer tools (the median, in each tool's frame, rounded, the grasp moved to the origin):
#: push: grasp on the handle 6 cm from the function point, sweep sideways;
#: reach: grasp 14 cm behind the tip, poke along the handle.
#: hammer: strike along the grasp -> function line, the function point 12 cm ahead of the grasp.
#: KETO's own hammer keypoints put it 2 cm ahead (the grasp right behind the head), but so short
#: a scaffold leaves the composition free; with 12 cm (about half a handle) it asks for a
#: handle, and in a 12-tool pilot (seed 0, older random streams) it gave tools KETO used in
#: 23/24 episodes against 17/24 with the 2 cm scaffold (docs/toolgen/README.md).
TASK_KEYPOINTS: dict[str, DesiredKeypoints] = {
    "hammer": DesiredKeypoints((0.0, 0.0, KEYPOINT_HEIGHT), (0.12, 0.0, KEYPOINT_HEIGHT), (1.0, 0.0)),
    "push": DesiredKeypoints((0.0, 0.0, KEYPOINT_HEIGHT), (0.06, 0.0, KEYPOINT_HEIGHT), (0.0, 1.0)),
    "reach": DesiredKeypoints((0.0, 0.0, KEYPOINT_HEIGHT), (-0.14, 0.0, KEYPOINT_HEIGHT), (-1.0, 0.0)),
}


def parse_keypoints(text: str, base: DesiredKeypoints | None) -> DesiredKeypoints:
    """Desired keypoints from JSON text or a JSON file, over a task's defaults.

    ``{"grasp": [x, y, z], "function": [x, y, z], "effect": [dx, dy]}`` in metres; any key left
    out keeps ``base``'s value, a point given as [x, y] sits at the default height. Problems raise
    a one-line :class:`KetoError`.
    """
    source = text
    path = Path(text)
    if not text.lstrip().startswith("{") and path.suffix.lower() == ".json":
        if not path.is_file():
            raise KetoError(f"--keypoints: no such file {text!r}")
        source = path.read_text(encoding="utf-8")
    try:
        data = json.loads(source)
    except ValueError as err:
        raise KetoError(f"--keypoints: not valid JSON ({str(err).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise KetoError("--keypoints: expected a JSON object with grasp, function and effect")
    unknown = sorted(set(data) - {"grasp", "function", "effect"})
    if unknown:
        raise KetoError(f"--keypoints: unknown key {unknown[0]!r} (expected grasp, function, effect)")
    if base is None and set(data) != {"grasp", "function", "effect"}:
        raise KetoError("--keypoints: this task has no default keypoints; give grasp, function and effect")

    def numbers(key: str, sizes: tuple[int, ...]) -> list[float]:
        value = data[key]
        if (not isinstance(value, list) or len(value) not in sizes
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
            raise KetoError(f"--keypoints: {key} must be a list of {' or '.join(map(str, sizes))} numbers")
        return [float(v) for v in value]

    values: dict[str, Any] = {} if base is None else dict(grasp=base.grasp, function=base.function, effect=base.effect)
    for key in ("grasp", "function"):
        if key in data:
            point = numbers(key, (2, 3))
            values[key] = tuple(point if len(point) == 3 else point + [KEYPOINT_HEIGHT])
    if "effect" in data:
        values["effect"] = tuple(numbers("effect", (2, 3))[:2])
    return DesiredKeypoints(**values)


# ------------------------------------------------------------------------------------ config

@dataclass(frozen=True)
class ToolGenConfig:
    """A tool-generation run.

    Args:
        task: hammer, push or reach (any task with a checkpoint and keypoints).
        out: run folder.
        count: generated tools (and as many random controls).
        parts: parts per tool (at least 2).
        seed: tool ``k`` comes from ``(seed, k)``; episode ``e`` of tool ``k`` uses env seed
            ``seed + e * count + k`` for the generated tool and its control alike.
        episodes_per_tool: KETO episodes per tool.
        workers: worker processes for the episodes.
        checkpoint: keypoint generator folder (default: the shipped model of the task); its
            evaluator is optimised through and its policy uses the tools.
        keypoints: desired keypoints (default: :data:`TASK_KEYPOINTS` of the task).
        restarts: random initialisations optimised together per tool.
        steps: gradient steps.
        lr, yaw_lr: Adam step sizes for translation (network units, 0.1 m) and yaw (rad); both
            fall linearly to a tenth over the steps.
        contact_weight, overlap_weight, surface_weight: penalty weights (per network unit squared).
        contact_depth: m, how deep each part must reach into an earlier one (footprints).
        max_inside: the largest share of a part that may lie inside another's footprint.
    """

    task: str
    out: Path
    count: int = 50
    parts: int = 2
    seed: int = 0
    episodes_per_tool: int = 1
    workers: int = 1
    checkpoint: str | None = None
    keypoints: DesiredKeypoints | None = None
    restarts: int = 12
    steps: int = 150
    lr: float = 0.03
    yaw_lr: float = 0.08
    contact_weight: float = 400.0
    overlap_weight: float = 100.0
    surface_weight: float = 400.0
    contact_depth: float = 0.005
    max_inside: float = 0.75

    def desired(self) -> DesiredKeypoints:
        if self.keypoints is not None:
            return self.keypoints
        if self.task not in TASK_KEYPOINTS:
            raise KetoError(f"no default keypoints for task {self.task!r}; pass --keypoints")
        return TASK_KEYPOINTS[self.task]

    def validate(self) -> None:
        from keto.tasks import TASKS

        if self.task not in TASKS:
            raise KetoError(f"unknown task {self.task!r} (expected one of {', '.join(TASKS)})")
        for name, value, low in (("--count", self.count, 1), ("--parts", self.parts, 2),
                                 ("--episodes-per-tool", self.episodes_per_tool, 1), ("--workers", self.workers, 1),
                                 ("--seed", self.seed, 0), ("restarts", self.restarts, 1), ("steps", self.steps, 0)):
            if not isinstance(value, int) or value < low:
                raise KetoError(f"{name} must be a whole number of at least {low}, got {value!r}")
        if self.count > MAX_COUNT:
            raise KetoError(f"--count must be at most {MAX_COUNT}, got {self.count}")
        if self.parts > 6:
            raise KetoError(f"--parts must be at most 6, got {self.parts}")
        if Path(self.out).exists() and not Path(self.out).is_dir():
            raise KetoError(f"--out {self.out} exists and is not a folder")
        self.desired()

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["out"] = str(self.out)
        d["keypoints"] = self.desired().to_dict()
        return d


# ------------------------------------------------------------------------------------ parts

STREAMS = ("parts", "optimise", "control")


def tool_rng(seed: int, index: int, stream: str = "parts") -> np.random.Generator:
    """A generator of tool ``index`` of a run with ``seed``: ``parts`` draws the parts and their
    clouds, ``optimise`` the restarts and subsamples, ``control`` the random composition. Separate
    streams keep the parts and the control the same whatever the optimiser's settings."""
    key = (0x746F6F6C, int(index), STREAMS.index(stream))
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(int(seed), spawn_key=key)))


def draw_parts(count: int, rng: np.random.Generator) -> list[Part]:
    """``count`` parts from the tool generator's part distribution, each at rest at the origin.

    Part 0 is a handle, part 1 a head, later ones spurs (the generator's three-part tools), each
    a random primitive of the generator's sizes.
    """
    from keto.tools.generator import _primitive

    parts = []
    for i in range(count):
        if i == 0:
            part = _primitive(rng, rng.uniform(*HANDLE_LENGTH), "handle", rng.uniform(*HANDLE_MASS))
        else:
            length = rng.uniform(*(HEAD_LENGTH if i == 1 else SPUR_LENGTH))
            part = _primitive(rng, length, "head" if i == 1 else "part", rng.uniform(*HEAD_MASS))
        parts.append(place(part, 0.0, 0.0, 0.0))
    return parts


def place(part: Part, x: float, y: float, yaw: float) -> Part:
    """The part at planar pose (x, y, yaw), lying flat with its lowest point on z = 0."""
    quat = Rotation.from_euler("z", yaw).as_quat()
    lowest = part.with_pose(np.zeros(3), quat).mesh().vertices[:, 2].min()
    return part.with_pose(np.array([x, y, -lowest]), quat)


@dataclass(frozen=True)
class PartCloud:
    """A part at rest at the origin: its top-visible surface points and its footprint polygon.

    ``normals`` (E, 2) and ``offsets`` (E,) are the footprint's edges: a planar point q is inside
    when every ``normals @ q - offsets`` is negative, and the largest value is its signed distance
    to the polygon (exact inside, a lower bound outside).
    """

    part: Part
    points: np.ndarray  # (M, 3)
    normals: np.ndarray
    offsets: np.ndarray
    area: float
    top: float  # highest z of the part
    outline: np.ndarray  # (K, 2) footprint polygon, counter-clockwise

    def signed(self, xy: np.ndarray) -> np.ndarray:
        """Signed distance (m) of rest-frame planar points (..., 2) to the footprint."""
        return (np.asarray(xy) @ self.normals.T - self.offsets).max(-1)

    @staticmethod
    def of(part: Part, count: int, rng: np.random.Generator) -> PartCloud:
        mesh = part.mesh()
        up = mesh.face_normals[:, 2]
        weight = mesh.area_faces * np.clip(up, 0.0, None)
        weight[up < 1e-3] = 0.0
        tri = mesh.triangles[rng.choice(len(weight), size=count, p=weight / weight.sum())]
        u, v = rng.random((2, count))
        flip = u + v > 1
        u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
        points = tri[:, 0] + u[:, None] * (tri[:, 1] - tri[:, 0]) + v[:, None] * (tri[:, 2] - tri[:, 0])
        hull = ConvexHull(mesh.vertices[:, :2])
        eq = hull.equations  # rows (nx, ny, c) with n . q + c <= 0 inside, n unit
        return PartCloud(part, points, eq[:, :2].copy(), -eq[:, 2].copy(), float(hull.volume),
                         float(mesh.vertices[:, 2].max()), mesh.vertices[hull.vertices, :2].copy())


def part_clouds(parts: Sequence[Part], rng: np.random.Generator, total: int = DENSE_POINTS) -> list[PartCloud]:
    """Each part's top surface, ``total`` points split in proportion to footprint area (the
    camera's uniform density)."""
    areas = np.array([ConvexHull(p.mesh().vertices[:, :2]).volume for p in parts])
    counts = np.maximum(16, np.round(total * areas / areas.sum()).astype(int))
    return [PartCloud.of(p, int(n), rng) for p, n in zip(parts, counts, strict=True)]


def compose(parts: Sequence[Part], poses: np.ndarray, name: str, family: str, friction: float) -> Tool:
    """A tool of ``parts`` (at rest at the origin) moved to planar ``poses`` (P, 3): x, y, yaw."""
    placed = []
    for part, (x, y, yaw) in zip(parts, np.asarray(poses, dtype=np.float64), strict=True):
        base = Rotation.from_quat(part.quaternion).as_euler("zyx")[0]
        placed.append(place(part, float(x), float(y), float(base + yaw)))
    return Tool(name=name, family=family, parts=tuple(placed), friction=float(friction), kind=family)


# ------------------------------------------------------------------------------------ 3-D checks

def _halfspaces(part: Part) -> tuple[np.ndarray, np.ndarray]:
    mesh = part.mesh()
    normals = mesh.face_normals
    return normals, np.einsum("ij,ij->i", normals, mesh.triangles[:, 0])


def overlap_depth(a: Part, b: Part) -> float:
    """Radius (m) of the largest ball inside both convex parts; negative when they are apart.

    A linear programme: maximise t subject to n . x + t <= d for every face plane of both.
    """
    na, da = _halfspaces(a)
    nb, db = _halfspaces(b)
    normals = np.vstack([na, nb])
    a_ub = np.hstack([normals, np.ones((len(normals), 1))])
    res = linprog(c=[0, 0, 0, -1], A_ub=a_ub, b_ub=np.concatenate([da, db]),
                  bounds=[(None, None)] * 3 + [(-1.0, 1.0)], method="highs")
    return float(-res.fun) if res.status == 0 else -1.0


def connected(tool: Tool, depth: float = CONNECTED_DEPTH) -> bool:
    """Whether the parts form one solid: the graph of pairwise overlaps (a ``depth`` ball fits
    inside both parts) is connected."""
    n = len(tool.parts)
    reached, frontier = {0}, [0]
    while frontier:
        i = frontier.pop()
        for j in range(n):
            if j not in reached and overlap_depth(tool.parts[i], tool.parts[j]) >= depth:
                reached.add(j)
                frontier.append(j)
    return len(reached) == n


# ------------------------------------------------------------------------------------ objective

def _rot(yaw: torch.Tensor) -> torch.Tensor:
    """(...,) -> (..., 2, 2) rotation matrices."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)


class Composer:
    """The parts' clouds and footprints as tensors, and the objective for batches of poses.

    Positions are in network units (0.1 m); poses are (R, P, 3): x, y, yaw per restart and part.
    """

    def __init__(self, clouds: Sequence[PartCloud], keypoints: DesiredKeypoints, config: ToolGenConfig) -> None:
        self.clouds = list(clouds)
        self.config = config
        self.points = torch.as_tensor(np.concatenate([c.points for c in clouds]) / SCALE, dtype=torch.float32)
        self.owner = torch.as_tensor(np.concatenate([np.full(len(c.points), i) for i, c in enumerate(clouds)]))
        self.slices = np.cumsum([0] + [len(c.points) for c in clouds])
        width = max(len(c.offsets) for c in clouds)
        # footprints padded to a common edge count by repeating an edge (same signed distance)
        normals = np.stack([np.concatenate([c.normals, np.repeat(c.normals[-1:], width - len(c.offsets), 0)])
                            for c in clouds])
        offsets = np.stack([np.concatenate([c.offsets, np.repeat(c.offsets[-1:], width - len(c.offsets))])
                            for c in clouds]) / SCALE
        self.normals = torch.as_tensor(normals, dtype=torch.float32)  # (P, E, 2)
        self.offsets = torch.as_tensor(offsets, dtype=torch.float32)  # (P, E)
        self.tops = torch.as_tensor([c.top / SCALE for c in clouds], dtype=torch.float32)
        kp = keypoints.as_array() / SCALE
        self.grasp = torch.as_tensor(kp[0], dtype=torch.float32)
        self.function = torch.as_tensor(kp[1], dtype=torch.float32)
        self.effect = torch.as_tensor(keypoints.direction, dtype=torch.float32)

    def world(self, poses: torch.Tensor) -> torch.Tensor:
        """(R, M, 3) composed cloud for poses (R, P, 3)."""
        rot = _rot(poses[..., 2])[:, self.owner]  # (R, M, 2, 2)
        xy = (rot @ self.points[:, :2].unsqueeze(-1)).squeeze(-1) + poses[:, self.owner, :2]
        return torch.cat([xy, self.points[:, 2:].expand(len(poses), -1, -1)], dim=-1)

    def signed(self, poses: torch.Tensor, cloud: torch.Tensor) -> torch.Tensor:
        """(R, P, M): signed distance of every cloud point to every part's footprint (units)."""
        rel = cloud[:, None, :, :2] - poses[:, :, None, :2]  # (R, P, M, 2)
        rot = _rot(poses[..., 2])  # (R, P, 2, 2); local = R^T rel
        local = torch.einsum("rpji,rpmj->rpmi", rot, rel)
        return (torch.einsum("pei,rpmi->rpme", self.normals, local) - self.offsets[None, :, None, :]).amax(-1)

    def visible(self, poses: torch.Tensor, cloud: torch.Tensor, signed: torch.Tensor) -> torch.Tensor:
        """(R, M) mask: points not hidden inside the footprint of another, taller part."""
        inside = signed < 0  # (R, P, M)
        other = self.owner[None, None, :] != torch.arange(len(self.clouds))[None, :, None]
        lower = cloud[:, None, :, 2] < self.tops[None, :, None]
        return ~(inside & other & lower).any(dim=1)

    def penalties(self, poses: torch.Tensor, cloud: torch.Tensor, signed: torch.Tensor) -> dict[str, torch.Tensor]:
        """Contact, overlap and surface terms, each (R,)."""
        cfg = self.config
        depth = cfg.contact_depth / SCALE
        r = len(poses)
        cut = self.slices
        contact = torch.zeros(r)
        overlap = torch.zeros(r)
        for j in range(1, len(self.clouds)):
            best = None
            for i in range(j):
                # deepest point common to both footprints, among both parts' points
                mask = (self.owner == i) | (self.owner == j)
                common = torch.minimum(-signed[:, i, mask], -signed[:, j, mask]).amax(-1)
                deficit = torch.relu(depth - common) ** 2
                best = deficit if best is None else torch.minimum(best, deficit)
                # share of each part inside the other (soft, 2 mm)
                in_i = torch.sigmoid(-signed[:, i, cut[j]:cut[j + 1]] / (0.002 / SCALE)).mean(-1)
                in_j = torch.sigmoid(-signed[:, j, cut[i]:cut[i + 1]] / (0.002 / SCALE)).mean(-1)
                overlap = overlap + torch.relu(torch.maximum(in_i, in_j) - cfg.max_inside) ** 2
            contact = contact + best
        tol = 0.003 / SCALE
        surface = torch.zeros(r)
        for point in (self.grasp, self.function):
            near = (cloud[..., :2] - point[:2]).norm(dim=-1).amin(-1)
            surface = surface + torch.relu(near - tol) ** 2
        return {"contact": contact, "overlap": overlap, "surface": surface}

    def logits(self, evaluator: torch.nn.Module, cloud: torch.Tensor, weights: torch.Tensor,
               generator: torch.Generator, count: int) -> torch.Tensor:
        """(R,) evaluator logits of the desired keypoints on ``count`` points drawn from each
        cloud with ``weights`` (1 for visible points), all in the differentiable canonical frame."""
        index = torch.multinomial(weights, count, replacement=bool((weights > 0).sum(-1).min() < count),
                                  generator=generator)
        pts = torch.gather(cloud, 1, index.unsqueeze(-1).expand(-1, -1, 3))
        canon, kp = canonical(pts, self.grasp, self.function, self.effect)
        return evaluator(canon, kp.unsqueeze(1))[:, 0]


def canonical(points: torch.Tensor, grasp: torch.Tensor, function: torch.Tensor,
              effect: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The cloud (R, N, 3) and the keypoint triple in the cloud's canonical frame (network units
    already): :class:`keto.models.frame.CanonicalFrame`, differentiable in the points.

    Returns the canonical cloud (R, N, 3) and triples (R, 8).
    """
    xy = points[..., :2]
    centre = xy.mean(dim=1, keepdim=True)
    rel = xy - centre
    sxx, syy = (rel[..., 0] ** 2).sum(-1), (rel[..., 1] ** 2).sum(-1)
    sxy = (rel[..., 0] * rel[..., 1]).sum(-1)
    angle = 0.5 * torch.atan2(2 * sxy, sxx - syy + 1e-9)  # the principal axis, up to sign
    with torch.no_grad():
        axis = torch.stack([torch.cos(angle), torch.sin(angle)], -1)
        flip = ((rel @ axis.unsqueeze(-1)).squeeze(-1) ** 3).sum(-1) < 0
    angle = angle + math.pi * flip.float()
    inverse = _rot(-angle)  # (R, 2, 2)
    cxy = torch.einsum("rij,rnj->rni", inverse, rel)
    canon = torch.cat([cxy, points[..., 2:]], dim=-1)
    g = torch.einsum("rij,rj->ri", inverse, grasp[:2] - centre[:, 0])
    f = torch.einsum("rij,rj->ri", inverse, function[:2] - centre[:, 0])
    e = torch.einsum("rij,j->ri", inverse, effect)
    r = len(points)
    triple = torch.cat([g, grasp[2].expand(r, 1), f, function[2].expand(r, 1), e], dim=-1)
    return canon, triple


# ------------------------------------------------------------------------------------ optimisation

@dataclass
class Composition:
    """The result of optimising one set of parts."""

    before: np.ndarray  # (P, 3) x, y (m), yaw: the winning restart's start
    after: np.ndarray  # (P, 3) optimised
    score_before: float  # evaluator probability of the desired keypoints, mean over fixed subsamples
    score_after: float
    penalties: dict[str, float]  # the winner's terms after optimisation (network units squared)
    restart: int
    history: list[float] = field(default_factory=list)  # the winner's logit every 10 steps


def _initial(clouds: Sequence[PartCloud], keypoints: DesiredKeypoints, restarts: int,
             rng: np.random.Generator) -> np.ndarray:
    """(R, P, 3) starts, metres and radians: every part centred at a random point of the segment
    from the grasp to the function point, jittered by 2 cm, and turned at random."""
    g, f = np.asarray(keypoints.grasp[:2]), np.asarray(keypoints.function[:2])
    p = len(clouds)
    along = rng.uniform(0, 1, (restarts, p, 1))
    poses = np.zeros((restarts, p, 3))
    poses[..., :2] = g + (f - g) * along + rng.normal(0, 0.02, (restarts, p, 2))
    poses[..., 2] = rng.uniform(-np.pi, np.pi, (restarts, p))
    return poses


@contextmanager
def _one_thread():
    """Torch on one thread: these tensors are small, and intra-op threads only add overhead (and
    stall badly when the cores are shared: 1.1 s instead of 65 ms per step, measured)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def optimise(evaluator: torch.nn.Module, clouds: Sequence[PartCloud], keypoints: DesiredKeypoints,
             config: ToolGenConfig, rng: np.random.Generator, points: int = 256) -> Composition:
    """Gradient ascent of the objective (module docstring) from ``config.restarts`` random
    starts at once; returns the best restart."""
    with _one_thread():
        return _optimise(evaluator, clouds, keypoints, config, rng, points)


def _optimise(evaluator: torch.nn.Module, clouds: Sequence[PartCloud], keypoints: DesiredKeypoints,
              config: ToolGenConfig, rng: np.random.Generator, points: int) -> Composition:
    generator = torch.Generator().manual_seed(int(rng.integers(2**62)))
    composer = Composer(clouds, keypoints, config)
    start = _initial(clouds, keypoints, config.restarts, rng)
    scale = np.array([1 / SCALE, 1 / SCALE, 1.0])
    xy = torch.tensor(start[..., :2] / SCALE, dtype=torch.float32, requires_grad=True)
    yaw = torch.tensor(start[..., 2], dtype=torch.float32, requires_grad=True)
    opt = torch.optim.Adam([{"params": [xy], "lr": config.lr}, {"params": [yaw], "lr": config.yaw_lr}])
    # the step size falls linearly to a tenth: large steps find the basin, small ones settle in it
    # despite the fresh subsample at every step
    decay = torch.optim.lr_scheduler.LambdaLR(opt, lambda k: 1.0 - 0.9 * k / max(config.steps, 1))
    evaluator.eval()
    frozen = [p for p in evaluator.parameters() if p.requires_grad]
    for p in frozen:
        p.requires_grad_(False)
    history: list[torch.Tensor] = []
    try:
        for step in range(config.steps):
            opt.zero_grad()
            poses = torch.cat([xy, yaw.unsqueeze(-1)], dim=-1)
            cloud = composer.world(poses)
            signed = composer.signed(poses, cloud)
            weights = composer.visible(poses, cloud, signed).float()
            logit = composer.logits(evaluator, cloud, weights, generator, points)
            pen = composer.penalties(poses, cloud, signed)
            objective = logit - config.contact_weight * pen["contact"] - config.overlap_weight * pen["overlap"] \
                - config.surface_weight * pen["surface"]
            (-objective.sum()).backward()
            opt.step()
            decay.step()
            if step % 10 == 0:
                history.append(logit.detach())
    finally:
        for p in frozen:
            p.requires_grad_(True)
    poses = torch.cat([xy, yaw.unsqueeze(-1)], dim=-1)
    after = poses.detach().numpy().astype(np.float64) / scale
    before_s, _ = evaluate_poses(evaluator, composer, start, generator)
    after_s, pens = evaluate_poses(evaluator, composer, after, generator)
    # the winner: the best objective with the score averaged over fixed subsamples (as a log
    # probability: a sure 0.99 and a noisy 0.999 differ by little, unlike their logits)
    objective = np.log(np.clip(after_s, 1e-6, 1)) - config.contact_weight * pens["contact"] \
        - config.overlap_weight * pens["overlap"] - config.surface_weight * pens["surface"]
    best = int(np.argmax(objective))
    return Composition(start[best], after[best], float(before_s[best]), float(after_s[best]),
                       {k: float(v[best]) for k, v in pens.items()}, best,
                       [float(h[best]) for h in history])


@torch.no_grad()
def evaluate_poses(evaluator: torch.nn.Module, composer: Composer, poses: np.ndarray,
                   generator: torch.Generator, samples: int = 8,
                   points: int = 256) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Mean evaluator probability over ``samples`` subsamples, and the penalties, per restart."""
    scale = np.array([1 / SCALE, 1 / SCALE, 1.0])
    t = torch.as_tensor(np.asarray(poses) * scale, dtype=torch.float32)
    if t.ndim == 2:
        t = t.unsqueeze(0)
    cloud = composer.world(t)
    signed = composer.signed(t, cloud)
    weights = composer.visible(t, cloud, signed).float()
    probs = torch.stack([torch.sigmoid(composer.logits(evaluator, cloud, weights, generator, points))
                         for _ in range(samples)]).mean(0)
    pens = composer.penalties(t, cloud, signed)
    return probs.double().numpy(), {k: v.double().numpy() for k, v in pens.items()}


# ------------------------------------------------------------------------------------ control, repair

def _rigid(poses: np.ndarray, clouds: Sequence[PartCloud], j: int, xy: np.ndarray) -> np.ndarray:
    """Rest-frame planar points of part ``j`` moved by its pose."""
    x, y, yaw = poses[j]
    c, s = math.cos(yaw), math.sin(yaw)
    return np.asarray(xy) @ np.array([[c, s], [-s, c]]) + np.array([x, y])


def _interior(cloud: PartCloud, depth: float, rng: np.random.Generator) -> np.ndarray:
    """A random rest-frame planar point of the part's top surface at least ``depth`` inside its
    footprint (or as deep as the part allows)."""
    sd = cloud.signed(cloud.points[:, :2])
    pool = np.flatnonzero(sd <= -depth)
    if len(pool) == 0:
        pool = np.flatnonzero(sd <= np.quantile(sd, 0.1))
    return cloud.points[rng.choice(pool), :2]


def random_composition(clouds: Sequence[PartCloud], rng: np.random.Generator, depth: float = 0.005,
                       tries: int = 50) -> tuple[np.ndarray, bool]:
    """The control: each part after the first, turned at random, attached at a random interior
    point of its own to a random interior point of a random earlier part. Returns poses (P, 3)
    and whether the 3-D parts are connected (redrawn up to ``tries`` times until they are)."""
    parts = [c.part for c in clouds]
    poses = np.zeros((len(clouds), 3))
    for _ in range(tries):
        poses[:] = 0.0
        poses[0, 2] = rng.uniform(-np.pi, np.pi)
        for j in range(1, len(clouds)):
            i = int(rng.integers(j))
            anchor = _rigid(poses, clouds, i, _interior(clouds[i], depth, rng)[None])[0]
            own = _interior(clouds[j], depth, rng)
            yaw = rng.uniform(-np.pi, np.pi)
            c, s = math.cos(yaw), math.sin(yaw)
            poses[j] = [*(anchor - np.array([[c, -s], [s, c]]) @ own), yaw]
        if connected(compose(parts, poses, "check", "random", 1.0)):
            return poses.copy(), True
    return poses.copy(), False


def repair(clouds: Sequence[PartCloud], poses: np.ndarray, step: float = 0.002,
           limit: int = 150) -> tuple[np.ndarray, bool]:
    """Slide parts that do not overlap an earlier one toward it until they do (a rare fallback
    for an optimum the contact term did not close). Returns the poses and whether it connected."""
    parts = [c.part for c in clouds]
    poses = np.array(poses, dtype=np.float64)
    for j in range(1, len(clouds)):
        def joined(j: int = j) -> bool:
            tool = compose(parts, poses, "check", "generated", 1.0)
            return any(overlap_depth(tool.parts[i], tool.parts[j]) >= CONNECTED_DEPTH for i in range(j))

        centres = [_rigid(poses, clouds, i, clouds[i].points[:, :2]).mean(0) for i in range(j)]
        mine = _rigid(poses, clouds, j, clouds[j].points[:, :2]).mean(0)
        target = min(centres, key=lambda c: float(np.linalg.norm(c - mine)))
        for _ in range(limit):
            if joined():
                break
            direction = target - _rigid(poses, clouds, j, clouds[j].points[:, :2]).mean(0)
            norm = np.linalg.norm(direction)
            if norm < 1e-6:
                break
            poses[j, :2] += step * direction / norm
    return poses, connected(compose(parts, poses, "check", "generated", 1.0))


# ------------------------------------------------------------------------------------ pictures

_COLOURS = ("#b8854d", "#8c8f9e", "#5a73a6", "#6aa36f", "#a65a8c", "#a6a05a")


def _draw(ax, clouds: Sequence[PartCloud], poses: np.ndarray, keypoints: DesiredKeypoints | None, title: str) -> None:
    from matplotlib.patches import Polygon

    for j, cloud in enumerate(clouds):
        outline = _rigid(poses, clouds, j, cloud.outline) * 100
        ax.add_patch(Polygon(outline, closed=True, facecolor=_COLOURS[j % len(_COLOURS)], alpha=0.55,
                             edgecolor="black", linewidth=0.8))
        pts = _rigid(poses, clouds, j, cloud.points[::4, :2]) * 100
        ax.scatter(pts[:, 0], pts[:, 1], s=0.4, color="black", alpha=0.35)
    if keypoints is not None:
        g, f = np.array(keypoints.grasp[:2]) * 100, np.array(keypoints.function[:2]) * 100
        ax.scatter(*g, s=60, color="#2ca02c", edgecolor="black", zorder=5, label="grasp")
        ax.scatter(*f, s=110, marker="*", color="#ff7f0e", edgecolor="black", zorder=5, label="function")
        ax.annotate("", xy=f + 5 * keypoints.direction, xytext=f, zorder=6,
                    arrowprops={"arrowstyle": "->", "color": "#d62728", "lw": 1.8})
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=8)
    ax.tick_params(labelsize=6)


def _frame(ax, clouds: Sequence[PartCloud], poses_list: Sequence[np.ndarray], keypoints: DesiredKeypoints) -> None:
    tip = np.asarray(keypoints.function[:2]) + EFFECT_LENGTH * keypoints.direction
    pts = [np.array([keypoints.grasp[:2], keypoints.function[:2], tip]) * 100]
    for poses in poses_list:
        pts += [_rigid(poses, clouds, j, c.outline) * 100 for j, c in enumerate(clouds)]
    allp = np.concatenate(pts)
    lo, hi = allp.min(0) - 3, allp.max(0) + 3
    centre, half = (lo + hi) / 2, (hi - lo).max() / 2
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)


def draw_tool(path: Path, clouds: Sequence[PartCloud], keypoints: DesiredKeypoints, record: dict[str, Any]) -> None:
    """The PNG of one generated tool: the optimiser's start, the result and the random control,
    with the desired keypoints (cm, tool frame) and the evaluator's scores."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    before, after, control = (np.array(record[k]) for k in ("poses_before", "poses_after", "poses_random"))
    fig, axes = plt.subplots(1, 3, figsize=(9, 3.3))
    _draw(axes[0], clouds, before, keypoints, f"before: score {record['score_before']:.3f}")
    _draw(axes[1], clouds, after, keypoints, f"after: score {record['score_after']:.3f}")
    _draw(axes[2], clouds, control, None, "control: random composition")
    for ax in axes[:2]:
        _frame(ax, clouds, [before, after], keypoints)
    axes[0].legend(fontsize=6, loc="lower left")
    fig.suptitle(f"{record['name']} ({record['task']}): " + " + ".join(p["shape"] for p in record["parts"]), fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


# ------------------------------------------------------------------------------------ one tool

def tool_parts(seed: int, count: int, index: int) -> tuple[list[Part], float, list[PartCloud]]:
    """Tool ``index``'s parts, friction and part clouds (its ``parts`` stream)."""
    rng = tool_rng(seed, index, "parts")
    parts = draw_parts(count, rng)
    friction = float(rng.uniform(0.8, 1.0))
    return parts, friction, part_clouds(parts, rng)


def generate_one(index: int, config: ToolGenConfig, model: Any) -> dict[str, Any]:
    """Draw, optimise, check, export and draw tool ``index`` (and its control); returns its record
    and writes ``records/gen-XXXX.json`` last. ``model`` is the task's KeypointGenerator: its
    evaluator is optimised through, and its best proposal on each composed cloud is recorded
    (``keto_generated`` / ``keto_random``: how much the policy itself will like the tool)."""
    with _one_thread():
        return _generate_one(index, config, model)


def _generate_one(index: int, config: ToolGenConfig, model: Any) -> dict[str, Any]:
    from keto.tools.export import export_tool

    start = time.perf_counter()
    out = Path(config.out)
    keypoints = config.desired()
    parts, friction, clouds = tool_parts(config.seed, config.parts, index)
    rng = tool_rng(config.seed, index, "optimise")
    evaluator = model.evaluator
    comp = optimise(evaluator, clouds, keypoints, config, rng)
    poses = comp.after
    name, control_name = f"gen-{index:04d}", f"rand-{index:04d}"
    is_connected = connected(compose(parts, poses, name, "generated", friction))
    repaired = False
    if not is_connected:
        poses, is_connected = repair(clouds, poses)
        repaired = True
    control, control_connected = random_composition(clouds, tool_rng(config.seed, index, "control"),
                                                    config.contact_depth)
    generator = torch.Generator().manual_seed(int(rng.integers(2**62)))
    composer = Composer(clouds, keypoints, config)
    scores, _ = evaluate_poses(evaluator, composer, poses, generator)
    best = [float(model.propose(visible_cloud(composer, q), rng).scores[0]) for q in (poses, control)]
    tool = compose(parts, poses, name, "generated", friction)
    folder = export_tool(tool, out / "tools")
    control_folder = export_tool(compose(parts, control, control_name, "random", friction), out / "random")
    record = {
        "index": index, "name": name, "task": config.task, "folder": str(folder.relative_to(out)),
        "control": str(control_folder.relative_to(out)),
        "parts": [{"shape": p.shape, "size": list(p.size), "role": p.role, "sides": p.sides, "mass": p.mass}
                  for p in parts],
        "friction": friction,
        "poses_before": comp.before.tolist(), "poses_after": poses.tolist(), "poses_random": control.tolist(),
        "score_before": comp.score_before, "score_optimised": comp.score_after, "score_after": float(scores[0]),
        "keto_generated": best[0], "keto_random": best[1],
        "penalties": comp.penalties, "restart": comp.restart,
        "connected": bool(is_connected), "repaired": repaired, "random_connected": bool(control_connected),
        "logit_history": comp.history,
    }
    (out / "png").mkdir(parents=True, exist_ok=True)
    draw_tool(out / "png" / f"{name}.png", clouds, keypoints, record)
    record["seconds"] = time.perf_counter() - start
    _write_json(out / "records" / f"{name}.json", record)
    return record


@torch.no_grad()
def visible_cloud(composer: Composer, poses: np.ndarray) -> np.ndarray:
    """The composed cloud's visible points (m, tool frame) for one composition (P, 3)."""
    t = torch.as_tensor(np.asarray(poses) * np.array([1 / SCALE, 1 / SCALE, 1.0]), dtype=torch.float32)[None]
    cloud = composer.world(t)
    keep = composer.visible(t, cloud, composer.signed(t, cloud))[0]
    return cloud[0, keep].double().numpy() * SCALE


def _write_json(path: Path, data: Any) -> None:
    """Atomic: a crash mid-write never leaves half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    os.replace(tmp, path)


def _read_json(path: Path) -> Any | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


# ------------------------------------------------------------------------------------ workers

_STATE: dict[str, Any] = {}


def _load_model(config: ToolGenConfig) -> Any:
    from keto.checkpoints import default_checkpoint
    from keto.models.generator import KeypointGenerator

    folder = config.checkpoint or default_checkpoint(config.task)
    return KeypointGenerator.load(Path(folder), config.task)


def _init_generate(config: ToolGenConfig) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    torch.set_num_threads(1)
    _STATE["config"], _STATE["model"] = config, _load_model(config)


def _generate_job(index: int) -> dict[str, Any]:
    return generate_one(index, _STATE["config"], _STATE["model"])


def _init_episodes(configs: dict[str, Any]) -> None:
    from keto.evaluation import Runner

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    torch.set_num_threads(1)
    _STATE["runners"] = {arm: Runner(c) for arm, c in configs.items()}


def _episode_job(job: tuple[str, int]) -> tuple[str, int, dict[str, Any]]:
    arm, index = job
    return arm, index, _STATE["runners"][arm].episode(index)


def _pool_map(function, jobs: list, workers: int, initializer, initargs: tuple):
    """Yield ``function(job)`` for every job, in this process (1 worker) or a spawn pool."""
    if workers == 1 or len(jobs) <= 1:
        threads = torch.get_num_threads()
        saved = dict(_STATE)
        try:
            initializer(*initargs)
            for job in jobs:
                yield function(job)
        finally:
            torch.set_num_threads(threads)
            _STATE.clear()
            _STATE.update(saved)
        return
    import multiprocessing as mp

    with mp.get_context("spawn").Pool(min(workers, len(jobs)), initializer=initializer, initargs=initargs) as pool:
        yield from pool.imap(function, jobs, chunksize=1)


# ------------------------------------------------------------------------------------ the run

ARMS = ("generated", "random")
_RESUME_KEYS = ("task", "count", "parts", "seed", "episodes_per_tool", "checkpoint", "keypoints", "restarts", "steps",
                "lr", "yaw_lr", "contact_weight", "overlap_weight", "surface_weight", "contact_depth", "max_inside")


def _eval_config(config: ToolGenConfig, arm: str):
    from keto.evaluation import EvalConfig

    folder = Path(config.out) / ("tools" if arm == "generated" else "random")
    return EvalConfig(task=config.task, policy="keto", tools=str(folder), episodes=config.count * config.episodes_per_tool,
                      seed=config.seed, workers=1, checkpoint=config.checkpoint)


def run_toolgen(config: ToolGenConfig, progress: bool = True) -> dict[str, Any]:
    """Generate ``config.count`` tools and their controls, run the KETO policy on both and write
    ``summary.json`` (see the module docstring for the folder). A rerun with the same settings
    resumes: finished tools and episodes are kept, the rest is done."""
    from tqdm import tqdm

    config.validate()
    out = Path(config.out)
    settings = {k: v for k, v in config.to_dict().items() if k in _RESUME_KEYS}
    previous = _read_json(out / "toolgen.json")
    if previous is not None:  # settings added since the run began count at their defaults
        defaults = ToolGenConfig(task=config.task, out=out).to_dict()
        previous = {**{k: defaults[k] for k in _RESUME_KEYS if k not in previous}, **previous}
    if previous is not None and previous != json.loads(json.dumps(settings)):
        changed = next(k for k in settings if previous.get(k) != json.loads(json.dumps(settings[k])))
        raise KetoError(f"{out} holds a toolgen run with other settings ({changed}: {previous.get(changed)!r}); "
                        "use another --out or the same settings to resume")
    if previous is None and out.is_dir() and any(out.iterdir()):
        raise KetoError(f"--out {out} is not empty and holds no toolgen run; choose a new folder")
    _load_model(config)  # a bad checkpoint fails before anything is written
    out.mkdir(parents=True, exist_ok=True)
    _write_json(out / "toolgen.json", settings)

    # 1. tools
    t0 = time.perf_counter()
    records: dict[int, dict[str, Any]] = {}
    for k in range(config.count):
        record = _read_json(out / "records" / f"gen-{k:04d}.json")
        if record is not None:
            records[k] = record
    todo = [k for k in range(config.count) if k not in records]
    with tqdm(total=config.count, initial=len(records), desc=f"toolgen {config.task}: composing", unit="tool",
              disable=not progress, dynamic_ncols=True, leave=False) as bar:
        for record in _pool_map(_generate_job, todo, config.workers, _init_generate, (config,)):
            records[record["index"]] = record
            bar.update(1)
            bar.set_postfix(score=f"{np.mean([r['score_after'] for r in records.values()]):.2f}")
    generate_seconds = time.perf_counter() - t0

    # 2. episodes
    t0 = time.perf_counter()
    log = out / "episodes.jsonl"
    done: dict[tuple[str, int], dict[str, Any]] = {}
    if log.exists():
        for line in log.read_text().splitlines():
            try:
                entry = json.loads(line)
            except ValueError:
                continue  # a line cut short by a crash: that episode runs again
            done[(entry["arm"], entry["index"])] = entry
    episodes = config.count * config.episodes_per_tool
    jobs = [(arm, i) for i in range(episodes) for arm in ARMS if (arm, i) not in done]
    configs = {arm: _eval_config(config, arm) for arm in ARMS}
    with tqdm(total=2 * episodes, initial=2 * episodes - len(jobs), desc=f"toolgen {config.task}: episodes",
              unit="ep", disable=not progress, dynamic_ncols=True, leave=False) as bar, log.open("a") as handle:
        for arm, index, record in _pool_map(_episode_job, jobs, config.workers, _init_episodes, (configs,)):
            entry = {"arm": arm, "index": index, **{k: record[k] for k in ("seed", "tool", "success", "grasped", "failure")}}
            handle.write(json.dumps(entry) + "\n")
            handle.flush()
            done[(arm, index)] = entry
            bar.update(1)
    summary = summarise(config, records, done)
    # wall time over every invocation of this run folder (a resumed run adds to it)
    spent = (_read_json(out / "summary.json") or {}).get("wall_seconds", {})
    summary["wall_seconds"] = {"compose": spent.get("compose", 0.0) + generate_seconds,
                               "episodes": spent.get("episodes", 0.0) + time.perf_counter() - t0}
    _write_json(out / "summary.json", summary)
    montage(out, out / "montage.png", summary)
    return summary


def _rate(successes: int, n: int) -> dict[str, Any]:
    lo, hi = wilson_interval(successes, n)
    return {"episodes": n, "successes": successes, "success_rate": successes / n if n else 0.0, "ci95": [lo, hi]}


def summarise(config: ToolGenConfig, records: dict[int, dict[str, Any]],
              episodes: dict[tuple[str, int], dict[str, Any]]) -> dict[str, Any]:
    """Per tool and totals: the scores, the KETO policy's success on each generated tool and its
    control with Wilson intervals, and the paired comparisons (same parts, same seeds): per
    episode pair (``paired``) and per tool (``paired_tools``), each with a two-sided sign test."""
    from scipy.stats import binomtest

    n = config.count
    tools = []
    totals = {arm: [] for arm in ARMS}
    failures: dict[str, dict[str, int]] = {arm: {} for arm in ARMS}
    pairs = {"both": 0, "generated_only": 0, "random_only": 0, "neither": 0}
    for k in range(n):
        rec = records[k]
        entry = {key: rec[key] for key in ("index", "name", "folder", "control", "score_before", "score_after",
                                          "keto_generated", "keto_random", "connected", "repaired", "random_connected",
                                          "seconds")}
        entry["parts"] = [p["shape"] for p in rec["parts"]]
        for arm in ARMS:
            results = [episodes[(arm, e * n + k)] for e in range(config.episodes_per_tool) if (arm, e * n + k) in episodes]
            entry[arm] = {"success": [r["success"] for r in results], "failure": [r["failure"] for r in results],
                          "seeds": [r["seed"] for r in results]}
            totals[arm] += [r["success"] for r in results]
            for r in results:
                if r["failure"] is not None:
                    failures[arm][r["failure"]] = failures[arm].get(r["failure"], 0) + 1
        for a, b in zip(entry["generated"]["success"], entry["random"]["success"], strict=True):
            pairs["both" if a and b else "generated_only" if a else "random_only" if b else "neither"] += 1
        tools.append(entry)
    discordant = pairs["generated_only"] + pairs["random_only"]
    pairs["sign_test_p"] = float(binomtest(pairs["generated_only"], discordant).pvalue) if discordant else 1.0
    # per tool (episodes of one tool are not independent): which arm's success rate is higher
    per_tool = {"generated_better": 0, "random_better": 0, "equal": 0}
    for entry in tools:
        g, r = (float(np.mean(entry[arm]["success"])) if entry[arm]["success"] else 0.0 for arm in ARMS)
        per_tool["generated_better" if g > r else "random_better" if r > g else "equal"] += 1
    split = per_tool["generated_better"] + per_tool["random_better"]
    per_tool["sign_test_p"] = float(binomtest(per_tool["generated_better"], split).pvalue) if split else 1.0
    return {
        "task": config.task, "config": config.to_dict(),
        "generated": {**_rate(sum(totals["generated"]), len(totals["generated"])), "failures": failures["generated"]},
        "random": {**_rate(sum(totals["random"]), len(totals["random"])), "failures": failures["random"]},
        "paired": pairs, "paired_tools": per_tool,
        "score_before_mean": float(np.mean([t["score_before"] for t in tools])),
        "score_after_mean": float(np.mean([t["score_after"] for t in tools])),
        "keto_generated_mean": float(np.mean([t["keto_generated"] for t in tools])),
        "keto_random_mean": float(np.mean([t["keto_random"] for t in tools])),
        "connected": sum(t["connected"] for t in tools), "repaired": sum(t["repaired"] for t in tools),
        "tools": tools,
    }


def one_line(summary: dict[str, Any]) -> str:
    def part(arm: str) -> str:
        r = summary[arm]
        lo, hi = r["ci95"]
        return f"{arm} {r['successes']}/{r['episodes']} = {100 * r['success_rate']:.1f}% ({100 * lo:.1f}-{100 * hi:.1f}%)"

    return (f"{summary['task']}: {part('generated')}, {part('random')}; evaluator score "
            f"{summary['score_before_mean']:.2f} -> {summary['score_after_mean']:.2f} "
            f"; KETO's best proposal {summary['keto_generated_mean']:.2f} on generated, "
            f"{summary['keto_random_mean']:.2f} on random tools")


def montage(out: Path, path: Path, summary: dict[str, Any], columns: int = 5) -> Path:
    """A figure of the first ``columns`` tools of a run: generated (top) and their random
    controls (bottom), with the evaluator score and the KETO episodes' outcome."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    config = summary["config"]
    keypoints = DesiredKeypoints(tuple(config["keypoints"]["grasp"]), tuple(config["keypoints"]["function"]),
                                 tuple(config["keypoints"]["effect"]))
    tools = summary["tools"][:columns]
    fig, axes = plt.subplots(2, len(tools), figsize=(2.2 * len(tools), 4.6), squeeze=False)
    for c, entry in enumerate(tools):
        record = _read_json(Path(out) / "records" / f"{entry['name']}.json")
        _, _, clouds = tool_parts(config["seed"], config["parts"], entry["index"])
        for r, (key, arm, score) in enumerate((("poses_after", "generated", "keto_generated"),
                                               ("poses_random", "random", "keto_random"))):
            outcome = entry[arm]["success"]
            mark = "".join("✓" if s else "✗" for s in outcome) or "-"
            ax = axes[r, c]
            _draw(ax, clouds, np.array(record[key]), keypoints if r == 0 else None,
                  f"{entry['name'] if r == 0 else entry['control'].split('/')[-1]}\n"
                  + (f"score {entry['score_after']:.2f}, " if r == 0 else "")
                  + f"best {entry[score]:.2f}, KETO {mark}")
            _frame(ax, clouds, [np.array(record[key])], keypoints)
            ax.set_xticks([])
            ax.set_yticks([])
    fig.suptitle(f"keto toolgen --task {summary['task']}: generated (top), same parts at random (bottom)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def run_cli(args: Any) -> int:
    """``keto toolgen``: the run from parsed command-line arguments; prints one line per run."""
    from keto.tasks import TASKS

    if args.task not in TASKS:
        raise KetoError(f"unknown task {args.task!r} (expected one of {', '.join(TASKS)})")
    keypoints = None
    if args.keypoints is not None:
        keypoints = parse_keypoints(args.keypoints, TASK_KEYPOINTS.get(args.task))
    config = ToolGenConfig(task=args.task, out=Path(args.out), count=args.count, parts=args.parts, seed=args.seed,
                           episodes_per_tool=args.episodes_per_tool, workers=args.workers,
                           checkpoint=args.checkpoint, keypoints=keypoints)
    summary = run_toolgen(config, progress=not args.quiet)
    print(one_line(summary))
    print(f"tools in {config.out / 'tools'}, controls in {config.out / 'random'}, "
          f"summary in {config.out / 'summary.json'}")
    return 0
