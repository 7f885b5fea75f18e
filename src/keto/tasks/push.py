"""Pushing: sweep a row of three objects forward at the same time.

**Task description.** Three cylinders stand in a row across the push direction. The robot
grasps the tool and sweeps it along the push direction so that every cylinder moves.

**Randomisations.** The tool and its drop pose; with ``layout="random"`` the row's position
(+-2 cm) and heading (+-10 degrees).

**Success conditions.** Every cylinder moved at least 5 cm along the push direction, and the
tool is still held at the end. A handle-end poke moves only the middle cylinder, so only a
broad face sweeping across the whole row succeeds (``measured-here.md`` section 8.2).
"""

from __future__ import annotations

import numpy as np

from keto.sim.pybullet import Sim
from keto.tasks.base import Measurement, Task

RADIUS, HEIGHT, MASS, FRICTION = 0.02, 0.05, 0.15, 0.5
SPACING = 0.045
SUCCESS_DISTANCE = 0.05


class Push(Task):
    name = "push"
    measurements = (Measurement("moved", (3,)),)
    # the target point is the middle of the row's near edge
    origin = (0.64, 0.10)
    tool_height = 0.01

    def load_scene(self, sim: Sim) -> None:
        self._names = []
        for i, dy in enumerate((-SPACING, 0.0, SPACING)):
            centre = self.frame.point(RADIUS, dy, HEIGHT / 2)
            name = f"cylinder{i}"
            sim.create_cylinder(name, RADIUS, HEIGHT, centre, mass=MASS, friction=FRICTION,
                                color=(0.2, 0.5, 0.8, 1))
            self._names.append(name)

    def start_action(self) -> None:
        self._start = [np.array(self.sim.pose(n)[0]) for n in self._names]

    def stroke(self) -> tuple[float, float, float]:
        # start 4 cm short of the row, sweep 10 cm past first contact
        return -0.04, 0.10, 0.15

    def evaluate(self) -> dict:
        start = getattr(self, "_start", None) or [np.array(self.sim.pose(n)[0]) for n in self._names]
        moved = [self.along(np.array(self.sim.pose(n)[0]) - s) for n, s in zip(self._names, start)]
        return {"goal": all(m >= SUCCESS_DISTANCE for m in moved), "moved": moved}
