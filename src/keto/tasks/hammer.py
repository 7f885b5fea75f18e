"""Hammering: drive a peg (the nail) further into its slot.

**Task description.** A peg sits half-way in a slot on the table, its free end facing the robot.
The robot grasps the tool and strikes the peg's free end along the slot axis.

**Randomisations.** The tool (drawn by the caller), its drop pose; with ``layout="random"`` the
slot's position (+-2 cm) and heading (+-10 degrees).

**Success conditions.** All of these, checked in this order (the first that fails names the
episode's ``failure``):

1. The grasp held the tool after the lift (else ``grasp_failed``).
2. No link of the robot touched the slot or the peg (the fixtures: one body, the peg is its
   link) at any physics step from the start of the grasp descent to the end of the final lift
   (else ``robot_contact``; the first contact's link, body and phase are recorded).
3. Both fingers still touch the tool, and the tool not the table, after the final lift (else
   ``tool_dropped``).
4. The peg moved at least 1 cm further into the slot between the end of the lift and the end
   of the episode (``peg_driven``; else ``task_failed``).

The tool's shift and turn in the hand (``slip``, ``slip_angle``) are recorded, not judged.

The peg is a stick-slip joint: it holds against 60 N while (nearly) at rest and gives way with
10 N once moving. 60 N is more than the grasp can push (about 42 N before the tool slides in the
hand) and 10 N less, so a steady push cannot drive it and a strike can. This needs 200 solver
iterations.
"""

from __future__ import annotations

from keto.sim.pybullet import Sim, p
from keto.tasks.base import Measurement, Task
from keto.tasks.contacts import Part

PEG_SIZE = (0.08, 0.02, 0.02)
PEG_OUT = 0.04  # how far the peg sticks out of the slot face
SLOT_SIZE = (0.06, 0.08)
STATIC_FORCE, KINETIC_FORCE = 60.0, 10.0
STICK_SPEED = 0.005
SUCCESS_DISTANCE = 0.01


class Hammer(Task):
    name = "hammer"
    measurements = (Measurement("peg_driven"),)
    fixtures = ("slot",)
    objects = ("peg",)
    origin = (0.74, 0.10)
    tool_height = 0.01
    solver_iterations = 200

    def load_scene(self, sim: Sim) -> None:
        peg_z = self.target_height()
        slot_height = peg_z + 0.03
        slot_centre = self.frame.point(PEG_OUT + SLOT_SIZE[0] / 2, 0.0, slot_height / 2)
        slot_shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=[SLOT_SIZE[0] / 2, SLOT_SIZE[1] / 2, slot_height / 2],
                                            physicsClientId=sim.client)
        slot_vis = p.createVisualShape(p.GEOM_BOX, halfExtents=[SLOT_SIZE[0] / 2, SLOT_SIZE[1] / 2, slot_height / 2],
                                       rgbaColor=[0.45, 0.3, 0.2, 1], physicsClientId=sim.client)
        peg_shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=[s / 2 for s in PEG_SIZE], physicsClientId=sim.client)
        peg_vis = p.createVisualShape(p.GEOM_BOX, halfExtents=[s / 2 for s in PEG_SIZE], rgbaColor=[0.8, 0.8, 0.2, 1],
                                      physicsClientId=sim.client)
        # the peg centre relative to the slot centre: its free end PEG_OUT in front of the slot face
        peg_offset = [-(SLOT_SIZE[0] / 2 + PEG_OUT) + PEG_SIZE[0] / 2, 0.0, peg_z - slot_height / 2]
        body = p.createMultiBody(
            baseMass=0, baseCollisionShapeIndex=slot_shape, baseVisualShapeIndex=slot_vis,
            basePosition=slot_centre.tolist(), baseOrientation=self.frame.quaternion(),
            linkMasses=[0.5], linkCollisionShapeIndices=[peg_shape], linkVisualShapeIndices=[peg_vis],
            linkPositions=[peg_offset], linkOrientations=[[0, 0, 0, 1]], linkInertialFramePositions=[[0, 0, 0]],
            linkInertialFrameOrientations=[[0, 0, 0, 1]], linkParentIndices=[0],
            linkJointTypes=[p.JOINT_PRISMATIC], linkJointAxis=[[1, 0, 0]], physicsClientId=sim.client)
        p.changeDynamics(body, 0, lateralFriction=0.5, physicsClientId=sim.client)
        # the slot must not hold the peg by contact: the joint alone models the fit
        p.setCollisionFilterPair(body, body, -1, 0, 0, physicsClientId=sim.client)
        p.changeDynamics(body, 0, jointLowerLimit=-0.01, jointUpperLimit=PEG_SIZE[0] - PEG_OUT,
                         physicsClientId=sim.client)
        sim.add("slot", body)
        self._slot = body
        self._set_friction(STATIC_FORCE)

    def object_part(self, name: str) -> Part:
        # the peg is the slot body's one link
        return Part(name, self._slot, 0) if name == "peg" else super().object_part(name)

    def _set_friction(self, force: float) -> None:
        p.setJointMotorControl2(self._slot, 0, p.VELOCITY_CONTROL, targetVelocity=0.0, force=force,
                                physicsClientId=self.sim.client)

    def peg_position(self) -> float:
        return float(p.getJointState(self._slot, 0, physicsClientId=self.sim.client)[0])

    def stroke(self) -> tuple[float, float, float]:
        # a 5 cm run-up and 3 cm of overdrive: the driven distance follows the overdrive
        return -0.05, 0.03, 0.6

    def start_action(self) -> None:
        self._start = self.peg_position()

    def on_step(self) -> None:
        speed = abs(p.getJointState(self._slot, 0, physicsClientId=self.sim.client)[1])
        self._set_friction(STATIC_FORCE if speed < STICK_SPEED else KINETIC_FORCE)

    def evaluate(self) -> dict:
        driven = self.peg_position() - self._start
        return {"goal": driven >= SUCCESS_DISTANCE, "peg_driven": driven}
