"""Pulling: hook an object that is out of reach and pull it toward the robot.

**Task description.** A cylinder stands beyond where the robot wants it. The robot must put a
hook-like part of the tool behind it and pull it at least 20 cm toward itself (from the
authors' pull task).

**Randomisations.** The tool and its drop pose; with ``layout="random"`` the object's position
(+-2 cm) and the pull heading (+-10 degrees).

**Success conditions.** All of these, checked in this order (the first that fails names the
episode's ``failure``):

1. The grasp held the tool after the lift (else ``grasp_failed``).
2. No link of the robot touched the cylinder (the fixture) at any physics step from the start
   of the grasp descent to the end of the final lift (else ``robot_contact``; the first
   contact's link, body and phase are recorded).
3. Both fingers still touch the tool, and the tool not the table, after the final lift (else
   ``tool_dropped``).
4. Between the end of the lift and the end of the episode the cylinder moved at least 20 cm
   along the pull direction (``moved``) and less than 5 cm across it (``sideways``; else
   ``task_failed``).

The tool's shift and turn in the hand (``slip``, ``slip_angle``) are recorded, not judged.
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
    fixtures = ("object",)
    objects = ("object",)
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
        delta = np.array(self.sim.pose("object")[0]) - self._start
        moved = self.along(delta)
        direction = self.frame.direction()
        side = float(abs(direction[0] * delta[1] - direction[1] * delta[0]))
        return {"goal": moved >= SUCCESS_DISTANCE and side < MAX_SIDEWAYS, "moved": moved, "sideways": side}
