"""Procedural tools: hammers and non-hammers built from 2-3 convex parts.

Sizes follow the authors' generator (handle 0.20-0.30 m long and 2-4 cm thick, head up to
0.20 m, handle 0.2-0.4 kg, head 0.04-0.08 kg). Each part's primitive is drawn independently, so
a head can be a different primitive from its handle.

* **hammer**: a handle with a head roughly perpendicular at its end (a T), the head shifted
  sideways by at most 30 % of its length and turned at most 15 degrees in the plane. Hammer
  heads are 0.10-0.20 m long.
* **other**: L shapes (head off to one side, 30-50 % of its length), X / crosses (the second
  part crossing partway along the handle), strongly tilted heads (35-55 degrees off
  perpendicular) and three-part shapes (a head plus a spur somewhere along the handle).

Every tool is a pure function of (split, family, index): the numbers come from a
``numpy.random.SeedSequence`` whose spawn key names the three, so the same call builds the
same tool in any process, and train, validation and test tools come from disjoint streams.
The validation sets (``val/hammer``, ``val/other``, 100 tools each) are for choosing settings and
for per-round learning curves, so the test sets are touched only by the final tables.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.spatial.transform import Rotation

from keto.tools.model import Part, Tool

# "val" comes last: a split's position is part of its stream's key, so adding it left the train
# and test tools bit-identical
SPLITS = ("train", "test", "val")
FAMILIES = ("hammer", "other")
SET_SIZE = 300
#: tools per family in each split
SPLIT_SIZES = {"train": SET_SIZE, "test": SET_SIZE, "val": 100}
#: every built-in set, in the order the CLI lists them
BUILTIN_SETS = tuple(f"{s}/{f}" for s in SPLITS for f in FAMILIES)

_ENTROPY = 0x6B65746F  # "keto": fixes the streams; changing it changes every built-in tool
PRIMITIVES = ("box", "cylinder", "capsule", "prism")
OTHER_KINDS = ("L", "X", "tilted", "three")


def tool_rng(split: str, family: str, index: int) -> np.random.Generator:
    """The generator that builds tool ``index`` of ``split/family``."""
    if split not in SPLITS or family not in FAMILIES:
        raise ValueError(f"unknown tool set {split}/{family}")
    if index < 0:
        raise ValueError(f"tool index must be non-negative, got {index}")
    key = (SPLITS.index(split), FAMILIES.index(family), int(index))
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(_ENTROPY, spawn_key=key)))


def _primitive(rng: np.random.Generator, length: float, role: str, mass: float) -> Part:
    shape = PRIMITIVES[rng.integers(len(PRIMITIVES))]
    if shape == "box":
        size = (length, rng.uniform(0.02, 0.04), rng.uniform(0.02, 0.04))
    else:
        diameter = rng.uniform(0.02, 0.04)
        size = (length, diameter, diameter)
    sides = int(rng.integers(5, 9)) if shape == "prism" else 0
    return Part(shape, tuple(float(s) for s in size), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), float(mass), role, sides)


def _place(part: Part, x: float, y: float, yaw: float, tilt: float) -> Part:
    """Put a part at (x, y) with a heading and a small out-of-plane tilt, resting on z = 0."""
    quat = Rotation.from_euler("zyx", [yaw, 0.0, tilt]).as_quat()
    placed = part.with_pose(np.array([x, y, 0.0]), quat)
    lowest = placed.mesh().vertices[:, 2].min()
    return part.with_pose(np.array([x, y, -lowest]), quat)


def _head_on_handle(rng: np.random.Generator, handle: Part, head: Part, along: float, offset: float,
                    turn: float, role: str = "head") -> Part:
    """A part crossing the handle axis at ``along`` (m from the handle centre).

    ``offset`` shifts the part along its own axis, ``turn`` turns it away from perpendicular.
    """
    yaw = np.pi / 2 + turn
    direction = np.array([np.cos(yaw), np.sin(yaw)])
    centre = np.array([along, 0.0]) + offset * direction
    tilt = rng.uniform(-1, 1) * np.deg2rad(6)
    return _place(Part(head.shape, head.size, head.position, head.quaternion, head.mass, role, head.sides),
                  centre[0], centre[1], yaw, tilt)


def generate_tool(split: str, family: str, index: int) -> Tool:
    """Build tool ``index`` of the built-in set ``split/family`` (deterministic)."""
    rng = tool_rng(split, family, index)
    handle_length = rng.uniform(0.20, 0.30)
    handle = _place(_primitive(rng, handle_length, "handle", rng.uniform(0.2, 0.4)), 0.0, 0.0, 0.0, 0.0)
    end = handle_length / 2
    friction = float(rng.uniform(0.8, 1.0))
    if family == "hammer":
        head = _primitive(rng, rng.uniform(0.10, 0.20), "head", rng.uniform(0.04, 0.08))
        offset = rng.uniform(-0.3, 0.3) * head.size[0]
        turn = rng.uniform(-1, 1) * 0.15 * np.pi / 2
        parts = [handle, _head_on_handle(rng, handle, head, end, offset, turn)]
        kind = "T"
    else:
        kind = OTHER_KINDS[rng.integers(len(OTHER_KINDS))]
        head = _primitive(rng, rng.uniform(0.06, 0.20), "head", rng.uniform(0.04, 0.08))
        sign = rng.choice([-1.0, 1.0])
        if kind == "L":
            offset = sign * rng.uniform(0.3, 0.5) * head.size[0]
            parts = [handle, _head_on_handle(rng, handle, head, end, offset, rng.uniform(-1, 1) * 0.15 * np.pi)]
        elif kind == "X":
            along = rng.uniform(-0.3, 0.3) * handle_length
            offset = rng.uniform(-0.3, 0.3) * head.size[0]
            parts = [handle, _head_on_handle(rng, handle, head, along, offset, rng.uniform(-1, 1) * 0.15 * np.pi)]
        elif kind == "tilted":
            offset = rng.uniform(-0.3, 0.3) * head.size[0]
            turn = sign * rng.uniform(np.deg2rad(35), np.deg2rad(55))
            parts = [handle, _head_on_handle(rng, handle, head, end, offset, turn)]
        else:  # three parts: a head at the end and a spur along the handle
            offset = rng.uniform(-0.5, 0.5) * head.size[0]
            spur = _primitive(rng, rng.uniform(0.05, 0.12), "part", rng.uniform(0.04, 0.08))
            along = rng.uniform(-0.35, 0.2) * handle_length
            spur_turn = rng.uniform(-0.25, 0.25) * np.pi
            parts = [handle,
                     _head_on_handle(rng, handle, head, end, offset, rng.uniform(-1, 1) * 0.2 * np.pi),
                     _head_on_handle(rng, handle, spur, along, sign * spur.size[0] / 2, spur_turn, role="part")]
    name = f"{split}/{family}/{index:04d}"
    return Tool(name=name, family=family, parts=tuple(parts), friction=friction, kind=kind)


@lru_cache(maxsize=16)
def builtin_set(name: str, count: int | None = None) -> tuple[Tool, ...]:
    """The first ``count`` tools (default: all) of a built-in set such as ``test/hammer``."""
    if name not in BUILTIN_SETS:
        raise ValueError(f"unknown tool set {name!r} (built-in sets: {', '.join(BUILTIN_SETS)})")
    split, family = name.split("/")
    size = SPLIT_SIZES[split]
    count = size if count is None else count
    if not 0 < count <= size:
        raise ValueError(f"the built-in set {name} has {size} tools; asked for {count}")
    return tuple(generate_tool(split, family, i) for i in range(count))
