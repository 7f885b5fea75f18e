"""Reaching: poke a target object that sits inside a tunnel.

**Task description.** A cube lies inside a narrow tunnel with walls and a ceiling. The robot's
hand cannot enter (the closed fingers span 9.2 cm, the tunnel is 8 cm wide and 5.2 cm high), so
it must hold the tool so that a thin part enters the tunnel and pushes the cube along it.

**Randomisations.** The tool and its drop pose; with ``layout="random"`` the tunnel's position
(+-2 cm) and heading (+-10 degrees).

**Success conditions.** All of these, checked in this order (the first that fails names the
episode's ``failure``):

1. The grasp held the tool after the lift (else ``grasp_failed``).
2. No link of the robot touched either wall, the ceiling or the cube (the fixtures) at any
   physics step from the start of the grasp descent to the end of the final lift (else
   ``robot_contact``; the first contact's link, body and phase are recorded).
3. Both fingers still touch the tool, and the tool not the table, after the final lift (else
   ``tool_dropped``).
4. The cube moved at least 1 cm along the tunnel (projected on the poke direction) between the
   end of the lift and the end of the episode (``moved``; else ``task_failed``).

The tool's shift and turn in the hand (``slip``, ``slip_angle``) are recorded, not judged.
"""

from __future__ import annotations

import numpy as np

from keto.sim.pybullet import Sim
from keto.tasks.base import Measurement, Task

WIDTH, HEIGHT, LENGTH, WALL = 0.08, 0.052, 0.20, 0.01
CUBE, CUBE_MASS, FRICTION = 0.035, 0.1, 0.5
CUBE_DEPTH = 0.0425  # near face of the cube inside the entrance
SUCCESS_DISTANCE = 0.01


class Reach(Task):
    name = "reach"
    measurements = (Measurement("moved"),)
    fixtures = ("wall_left", "wall_right", "ceiling", "cube")
    objects = ("cube",)
    # the target point is the centre of the cube's near face
    origin = (0.64, 0.10)
    tool_height = 0.005
    withdraw = CUBE_DEPTH + 0.06  # out of the tunnel before lifting past the ceiling

    def target_height(self) -> float:
        return CUBE / 2

    def load_scene(self, sim: Sim) -> None:
        entrance = -CUBE_DEPTH
        colour = (0.55, 0.55, 0.5, 1)
        q = self.frame.quaternion()
        for name, (x, y, z), half in (
            ("wall_left", (entrance + LENGTH / 2, WIDTH / 2 + WALL / 2, (HEIGHT + WALL) / 2),
             (LENGTH / 2, WALL / 2, (HEIGHT + WALL) / 2)),
            ("wall_right", (entrance + LENGTH / 2, -WIDTH / 2 - WALL / 2, (HEIGHT + WALL) / 2),
             (LENGTH / 2, WALL / 2, (HEIGHT + WALL) / 2)),
            ("ceiling", (entrance + LENGTH / 2, 0.0, HEIGHT + WALL / 2), (LENGTH / 2, WIDTH / 2 + WALL, WALL / 2)),
        ):
            sim.create_box(name, half, self.frame.point(x, y, z), orientation=q, color=colour)
        sim.create_box("cube", (CUBE / 2,) * 3, self.frame.point(CUBE / 2, 0.0, CUBE / 2), mass=CUBE_MASS,
                       friction=FRICTION, orientation=q, color=(0.8, 0.2, 0.2, 1))

    def start_action(self) -> None:
        self._start = np.array(self.sim.pose("cube")[0])

    def stroke(self) -> tuple[float, float, float]:
        # the tip starts 2 cm outside the entrance and ends 3 cm past the cube's near face
        return -(CUBE_DEPTH + 0.02), 0.03, 0.1

    def evaluate(self) -> dict:
        moved = self.along(np.array(self.sim.pose("cube")[0]) - self._start)
        return {"goal": moved >= SUCCESS_DISTANCE, "moved": moved}
