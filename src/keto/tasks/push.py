"""Pushing: sweep a row of three objects forward at the same time.

**Task description.** Three cylinders stand in a row across the push direction. The robot
grasps the tool and sweeps it along the push direction so that every cylinder moves.

**Randomisations.** The tool and its drop pose; with ``layout="random"`` the row's position
(+-2 cm) and heading (+-10 degrees).

**Success conditions.** All of these, checked in this order (the first that fails names the
episode's ``failure``):

1. The grasp held the tool after the lift (else ``grasp_failed``).
2. No link of the robot touched any of the three cylinders (the fixtures) at any physics step
   from the start of the grasp descent to the end of the final lift (else ``robot_contact``;
   the first contact's link, cylinder and phase are recorded). The cylinders must be moved by
   the tool alone.
3. At the end of the episode every cylinder stands upright within 30 degrees (its axis against
   the vertical, ``tilt``) with its centre above the table top and inside the table's extent
   (else ``object_toppled``; ``toppled`` says which).
4. Both fingers still touch the tool, and the tool not the table, after the final lift (else
   ``tool_dropped``).
5. Every cylinder moved at least 5 cm along the push direction between the end of the lift and
   the end of the episode (``moved``; else ``task_failed``).

The tool's shift and turn in the hand (``slip``, ``slip_angle``) are recorded, not judged. A
handle-end poke moves only the middle cylinder, so only a broad face sweeping across the whole
row succeeds.
"""

from __future__ import annotations

import numpy as np

from keto.sim.pybullet import Sim, p
from keto.tasks.base import Measurement, Task

RADIUS, HEIGHT, MASS, FRICTION = 0.02, 0.05, 0.15, 0.5
SPACING = 0.045
SUCCESS_DISTANCE = 0.05
MAX_TILT = 30.0  # degrees from upright


class Push(Task):
    name = "push"
    measurements = (Measurement("moved", (3,)), Measurement("tilt", (3,)), Measurement("toppled", (3,), "bool"))
    fixtures = ("cylinder0", "cylinder1", "cylinder2")
    objects = fixtures
    # the target point is the middle of the row's near edge
    origin = (0.64, 0.10)
    tool_height = 0.01

    def load_scene(self, sim: Sim) -> None:
        for i, dy in enumerate((-SPACING, 0.0, SPACING)):
            centre = self.frame.point(RADIUS, dy, HEIGHT / 2)
            sim.create_cylinder(f"cylinder{i}", RADIUS, HEIGHT, centre, mass=MASS, friction=FRICTION,
                                color=(0.2, 0.5, 0.8, 1))

    def start_action(self) -> None:
        self._start = [np.array(self.sim.pose(n)[0]) for n in self.objects]

    def stroke(self) -> tuple[float, float, float]:
        # start 4 cm short of the row, sweep 10 cm past first contact
        return -0.04, 0.10, 0.15

    def evaluate(self) -> dict:
        sim = self.sim
        table_low, table_high = (np.array(v) for v in p.getAABB(sim.body("table"), physicsClientId=sim.client))
        moved, tilt, toppled = [], [], []
        for name, start in zip(self.objects, self._start, strict=True):
            position, orientation = sim.pose(name)
            position = np.array(position)
            moved.append(self.along(position - start))
            # the cylinder's axis is its local z; its world z component is cos(tilt)
            x, y = orientation[0], orientation[1]
            angle = float(np.degrees(np.arccos(np.clip(1.0 - 2.0 * (x * x + y * y), -1.0, 1.0))))
            tilt.append(angle)
            on_table = (position[2] > table_high[2] and bool(np.all(position[:2] >= table_low[:2]))
                        and bool(np.all(position[:2] <= table_high[:2])))
            toppled.append(bool(angle > MAX_TILT or not on_table))
        out = {"goal": all(m >= SUCCESS_DISTANCE for m in moved), "moved": moved, "tilt": tilt, "toppled": toppled}
        if any(toppled):
            out["failure"] = "object_toppled"
        return out
