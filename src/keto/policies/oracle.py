"""The oracle: privileged keypoints read from the generator's part geometry.

It is the proof that each task can be done with these tools and this arm, and the upper bound
the learned policies are compared with. It needs labelled parts (a procedurally generated
tool), and refuses a user's tool, which has none.

Per task (d is the handle axis pointing toward the head, a the handle axis):

* **hammer**: grasp on the handle, clear of the head, near the tool's centre of mass; function
  point = the front-most point of the tool on the handle's line (the head's striking face);
  effect along d. The strike then goes along the handle, the grasp's strong direction: across
  the handle the Panda's grasp gives way at about 1 Nm (``docs/design-notes.md`` section 2).
* **push**: the same grasp; function point = the middle of the head's outer face; effect along
  that face's normal, so the whole face sweeps the row.
* **reach**: function point = the end of the handle with the longest free length; grasp as far
  behind it as the other parts allow, so the handle reaches into the tunnel while the hand stays
  out; effect along the handle toward that end.
* **pull**: function point on the inner face of the head on its longer side, just beside the
  handle, so the object sits in the hook; grasp near the centre of mass but at least
  ``PULL_GRASP_DISTANCE`` behind the function point (else as far behind as the handle allows),
  so the fingers pass clear of the object (the robot must not touch it); effect back along the
  handle.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from keto.errors import KetoError
from keto.keypoints import Keypoints
from keto.policies.base import KeypointPolicy
from keto.tools.model import Tool

FINGER_HALF_LENGTH = 0.04  # finger footprint half-length along the handle, with margin
FINGER_HALF_SPAN = 0.075  # open fingers' half-span across the handle, with margin
LINE_BAND = 0.008
MIN_GRASP_HEIGHT = 0.015  # fingertips reach 1.1 cm below the grasp frame
REACH_TIP_DISTANCE = 0.13  # tip ahead of the grasp: the hand stays out of the tunnel
HOOK_CLEARANCE = 0.025 + 0.012  # pull object's radius + clearance beside the handle
#: the object beside the handle lies 4-9 cm behind the function point while the tool lands;
#: the fingers' own half-length and a margin make 12 cm (closer grasps graze it on 16 of 20 tools)
PULL_GRASP_DISTANCE = 0.12


@lru_cache(maxsize=2048)
def _surface(tool: Tool) -> tuple[np.ndarray, np.ndarray]:
    """Surface samples (tool frame) and their part index; fixed per tool."""
    rng = np.random.default_rng(0)
    points, owners = [], []
    for index, part in enumerate(tool.parts):
        area = tool.meshes[index].area
        count = int(np.clip(area * 1.5e5, 200, 3000))
        pts = Tool(tool.name, tool.family, (part,)).sample_surface(count, rng)
        points.append(pts)
        owners.append(np.full(len(pts), index))
    return np.concatenate(points), np.concatenate(owners)


class OraclePolicy(KeypointPolicy):
    name = "oracle"
    privileged = True
    select_grasp = False

    def __init__(self, task: str) -> None:
        if task not in ("hammer", "push", "reach", "pull"):
            raise KetoError(f"the oracle has no rule for task {task!r}")
        self.task = task

    def keypoints(self, obs, rng, privileged: dict[str, Any] | None = None) -> Keypoints:
        if privileged is None:
            raise KetoError("the oracle needs privileged state (KetoEnv.privileged())")
        tool: Tool = privileged["tool"]
        if not tool.labelled:
            raise KetoError(f"the oracle needs a tool with labelled parts; {tool.name!r} has none "
                            "(a user's tool): use another policy")
        geo = _Geometry(tool, privileged["tool_position"], privileged["tool_quaternion"])
        return getattr(self, f"_{self.task}")(geo)

    # -- per task ------------------------------------------------------------------------------
    def _hammer(self, g: _Geometry) -> Keypoints:
        d = g.head_side
        s = g.grasp_near(g.com_along)
        front = g.front_on_line(d)
        return g.keypoints(s, g.point(front, 0.0), d * g.axis)

    def _push(self, g: _Geometry) -> Keypoints:
        s = g.grasp_near(g.com_along)
        grasp_xy = g.point(s, 0.0)
        head = g.points[g.owners == g.head_index]
        centre = g.world_centre(g.head_index)
        axis = g.world_axis(g.head_index)
        normal = np.array([-axis[1], axis[0]])
        if normal @ (centre - grasp_xy) < 0:
            normal = -normal
        reach = float(np.max((head - centre) @ normal))
        function = centre + reach * normal
        return g.keypoints(s, function, normal)

    def _reach(self, g: _Geometry) -> Keypoints:
        side = max((+1.0, -1.0), key=g.free_length)
        tip = g.front_on_line(side)
        candidates = [s for s in g.clear_grasps() if side * (tip - s) >= REACH_TIP_DISTANCE]
        s = max(candidates, key=lambda v: side * (tip - v)) if candidates else g.grasp_near(tip - side * 0.15)
        return g.keypoints(s, g.point(tip, 0.0), side * g.axis)

    def _pull(self, g: _Geometry) -> Keypoints:
        d = g.head_side
        head = g.points[g.owners == g.head_index]
        across = g.across(head)
        side = max((+1.0, -1.0), key=lambda v: float(np.max(v * across)))
        offset = side * (g.handle_half_width + HOOK_CLEARANCE)
        band = head[np.abs(across - offset) < 0.01]
        if len(band) == 0:
            band = head
        inner = float(np.min(d * g.along(band))) * d
        clear = g.clear_grasps()
        behind = [v for v in clear if d * (inner - v) >= PULL_GRASP_DISTANCE]
        if behind:
            s = min(behind, key=lambda v: abs(v - g.com_along))
        elif clear:
            s = max(clear, key=lambda v: d * (inner - v))
        else:
            s = g.grasp_near(g.com_along)
        return g.keypoints(s, g.point(inner, offset), -d * g.axis)


class _Geometry:
    """The tool's parts in the world, in handle coordinates (along / across the handle axis)."""

    def __init__(self, tool: Tool, position: np.ndarray, quaternion: np.ndarray) -> None:
        self.tool = tool
        self.rotation = Rotation.from_quat(quaternion)
        self.position = np.asarray(position, dtype=float)
        local, self.owners = _surface(tool)
        self.world3 = self.rotation.apply(local) + self.position
        self.points = self.world3[:, :2]
        self.handle_index = next(i for i, part in enumerate(tool.parts) if part.role == "handle")
        heads = [i for i, part in enumerate(tool.parts) if part.role == "head"]
        self.head_index = heads[0] if heads else next(i for i in range(len(tool.parts)) if i != self.handle_index)
        handle = tool.parts[self.handle_index]
        self.length = handle.size[0]
        self.handle_half_width = handle.size[1] / 2
        self.centre = self.world_centre(self.handle_index)
        self.axis = self.world_axis(self.handle_index)
        self.normal = np.array([-self.axis[1], self.axis[0]])
        handle_pts = self.world3[self.owners == self.handle_index]
        self.grasp_z = max(float(handle_pts[:, 2].max() + handle_pts[:, 2].min()) / 2, MIN_GRASP_HEIGHT)
        self.others = self.points[self.owners != self.handle_index]
        com = self.rotation.apply(tool.mass_properties.com) + self.position
        self.com_along = float(self.along(com[None, :2])[0])
        head_along = float(np.mean(self.along(self.points[self.owners == self.head_index])))
        self.head_side = 1.0 if head_along >= 0 else -1.0

    def world_centre(self, index: int) -> np.ndarray:
        return (self.rotation.apply(self.tool.parts[index].position) + self.position)[:2]

    def world_axis(self, index: int) -> np.ndarray:
        part_axis = Rotation.from_quat(self.tool.parts[index].quaternion).apply([1.0, 0.0, 0.0])
        axis = self.rotation.apply(part_axis)[:2]
        return axis / np.linalg.norm(axis)

    def along(self, pts: np.ndarray) -> np.ndarray:
        return (pts - self.centre) @ self.axis

    def across(self, pts: np.ndarray) -> np.ndarray:
        return (pts - self.centre) @ self.normal

    def point(self, along: float, across: float) -> np.ndarray:
        return self.centre + along * self.axis + across * self.normal

    def clear_grasps(self) -> list[float]:
        """Positions along the handle where the open fingers touch no other part."""
        limit = self.length / 2 - 0.025
        out = []
        other_along, other_across = self.along(self.others), self.across(self.others)
        for s in np.linspace(-limit, limit, 41):
            near = (np.abs(other_along - s) < FINGER_HALF_LENGTH) & (np.abs(other_across) < FINGER_HALF_SPAN)
            if not near.any():
                out.append(float(s))
        return out

    def grasp_near(self, along: float) -> float:
        clear = self.clear_grasps()
        if not clear:
            return float(np.clip(along, -self.length / 2 + 0.025, self.length / 2 - 0.025))
        return min(clear, key=lambda s: abs(s - along))

    def front_on_line(self, side: float) -> float:
        """Along-coordinate of the tool's furthest point on the handle line toward ``side``."""
        band = self.points[np.abs(self.across(self.points)) < LINE_BAND]
        return float(np.max(side * self.along(band))) * side

    def free_length(self, side: float) -> float:
        """Length of bare handle at the ``side`` end, before any other part."""
        others = self.others[np.abs(self.across(self.others)) < FINGER_HALF_SPAN]
        if len(others) == 0:
            return self.length
        return self.length / 2 - float(np.max(side * self.along(others)))

    def keypoints(self, s: float, function_xy: np.ndarray, direction: np.ndarray) -> Keypoints:
        grasp_xy = self.point(s, 0.0)
        grasp = np.array([grasp_xy[0], grasp_xy[1], self.grasp_z])
        function = np.array([function_xy[0], function_xy[1], self.grasp_z])
        yaw = float(np.arctan2(self.axis[1], self.axis[0]))
        return Keypoints(grasp, yaw, function, function + 0.05 * np.append(direction, 0.0))
