"""The contact monitor behind the shared no-touch rule and the per-object contact counts.

After every physics step from the start of the robot's motion to the end of the episode it asks
PyBullet once for the robot's contacts and once for the tool's, and keeps

* the first robot contact with any fixture (a body the robot must never touch): the robot link,
  what it touched and the phase the episode was in;
* per task object, how many steps the tool and the robot were touching it.

A contact is a point of PyBullet's contact manifold at zero or negative distance: the two
bodies touch or interpenetrate. The manifold also keeps points a little apart (within the
collision margin); those are near misses, not touches, and never fail an episode.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from keto.sim.pybullet import Sim, p

#: a manifold point counts as a touch at this distance (m) or less
TOUCH_DISTANCE = 0.0
#: the parts of an episode, in order; the environment sets the current one
PHASES = ("grasp", "lift", "approach", "stroke", "settle", "retreat", "final_lift")


@dataclass(frozen=True)
class Part:
    """A task object: one link of a body (link -1 is the base)."""

    name: str
    body: int
    link: int = -1

    def position(self, sim: Sim) -> np.ndarray:
        """World position of the link frame."""
        if self.link < 0:
            return np.array(p.getBasePositionAndOrientation(self.body, physicsClientId=sim.client)[0])
        return np.array(p.getLinkState(self.body, self.link, physicsClientId=sim.client)[4])


@dataclass(frozen=True)
class Contact:
    """The first robot contact with a fixture: robot link name, what it touched, and when."""

    link: str
    body: str
    phase: str


class ContactMonitor:
    """An after-step callback (see :class:`keto.sim.pybullet.Sim`) watching one episode.

    Args:
        sim: the world.
        robot, tool: body ids.
        fixtures: body id -> name, for every body the robot must not touch (all its links).
        objects: the task objects; a contact with one is reported under the object's name.
    """

    def __init__(self, sim: Sim, robot: int, tool: int, fixtures: Mapping[int, str], objects: Sequence[Part]) -> None:
        self.client = sim.client
        self.robot, self.tool = robot, tool
        self.fixtures = dict(fixtures)
        self.objects = list(objects)
        self._index = {(o.body, o.link): i for i, o in enumerate(self.objects)}
        self.link_names = {-1: p.getBodyInfo(robot, physicsClientId=sim.client)[0].decode()}
        for j in range(p.getNumJoints(robot, physicsClientId=sim.client)):
            self.link_names[j] = p.getJointInfo(robot, j, physicsClientId=sim.client)[12].decode()
        self.phase = PHASES[0]
        self.first: Contact | None = None
        self.tool_steps = np.zeros(len(self.objects), dtype=np.int64)
        self.robot_steps = np.zeros(len(self.objects), dtype=np.int64)

    def __call__(self) -> None:
        fixtures, index = self.fixtures, self._index
        touched: set[int] = set()
        for c in p.getContactPoints(bodyA=self.robot, physicsClientId=self.client):
            body = c[2]
            if body not in fixtures or c[8] > TOUCH_DISTANCE:
                continue
            i = index.get((body, c[4]))
            if i is not None:
                touched.add(i)
            if self.first is None:
                what = self.objects[i].name if i is not None else fixtures[body]
                self.first = Contact(self.link_names[c[3]], what, self.phase)
        for i in touched:
            self.robot_steps[i] += 1
        if not index:
            return
        touched = {index[(c[2], c[4])] for c in p.getContactPoints(bodyA=self.tool, physicsClientId=self.client)
                   if (c[2], c[4]) in index and c[8] <= TOUCH_DISTANCE}
        for i in touched:
            self.tool_steps[i] += 1
