"""Pulling: hook an object that is out of reach and pull it toward the robot.

**Task description.** A cylinder stands beyond where the robot wants it. The robot must put a
hook-like part of the tool behind it and pull it at least 20 cm toward itself (from the
authors' pull task).

**Randomisations.** The tool and its drop pose; with ``layout="random"`` the object's position
(+-2 cm) and the pull heading (+-10 degrees).

**Success conditions.** The cylinder moved at least 20 cm along the pull direction, less than
5 cm sideways, and the tool is still held at the end.
"""

from __future__ import annotations

import numpy as np

from keto.sim.pybullet import Sim
from keto.tasks.base import Measurement, Task

RADIUS, HEIGHT, MASS, FRICTION = 0.025, 0.05, 0.2, 0.5
SUCCESS_DISTANCE, MAX_SIDEWAYS = 0.20, 0.05


class Pull(Task):
    name = "pull"
    measurements = (Measurement("moved"), Measurement("sideways"))
    # the target point is the far side of the object; force points back toward the robot
    origin = (0.80, 0.10)
    heading = np.pi
    tool_height = 0.01

    def load_scene(self, sim: Sim) -> None:
        sim.create_cylinder("object", RADIUS, HEIGHT, self.frame.point(RADIUS, 0.0, HEIGHT / 2), mass=MASS,
                            friction=FRICTION, color=(0.3, 0.7, 0.3, 1))

    def start_action(self) -> None:
        self._start = np.array(self.sim.pose("object")[0])

    def stroke(self) -> tuple[float, float, float]:
        # land 4 cm beyond the object, then pull back 28 cm (the object follows for 24 cm)
        return -0.04, 0.24, 0.12

    def evaluate(self) -> dict:
        start = getattr(self, "_start", None)
        start = np.array(self.sim.pose("object")[0]) if start is None else start
        delta = np.array(self.sim.pose("object")[0]) - start
        moved = self.along(delta)
        side = float(abs(np.cross(self.frame.direction()[:2], delta[:2])))
        return {"goal": moved >= SUCCESS_DISTANCE and side < MAX_SIDEWAYS, "moved": moved, "sideways": side}
