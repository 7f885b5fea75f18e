"""The Franka Panda: top-down grasps and Cartesian straight-line motions in position control.

Motions are planned before they run: each straight line is cut into control points, inverse
kinematics is solved for every point on a separate kinematics-only PyBullet client (so planning
never disturbs the world), and forward kinematics checks the residual. A point that misses by
more than ``IK_TOLERANCE`` rejects the motion with a reason; PyBullet's IK otherwise fails
silently near the edge of the workspace (``docs/design-notes.md`` section 1).

The two fingers are tied by a gear constraint: without it the grasp slides 1-2 cm along the
closing axis during any motion (``docs/design-notes.md`` section 1).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from keto.sim.pybullet import DATA_PATH, Sim, p

ARM_JOINTS = tuple(range(7))
FINGER_JOINTS = (9, 10)
GRASP_LINK = 11  # panda_grasptarget, between the fingertips
ARM_FORCES = (87.0,) * 4 + (12.0,) * 3
FINGER_FORCE = 20.0  # N, the URDF effort limit
FINGER_OPEN = 0.04  # m per finger: an 8 cm opening
LOWER = np.array([-2.9671, -1.8326, -2.9671, -3.1416, -2.9671, -0.0873, -2.9671])
UPPER = -LOWER
UPPER[3], UPPER[5] = 0.0, 3.8223
REST = np.array([0.0, -0.4, 0.0, -2.2, 0.0, 1.9, 0.8])
#: out of the camera's view (the camera looks at the tool spawn region at negative y)
HOME = np.array([1.2, -0.2, 0.0, -2.2, 0.0, 2.0, 0.8])
IK_TOLERANCE = 0.005  # m
IK_ANGLE_TOLERANCE = np.deg2rad(5)
CONTROL_STEPS = 4  # physics steps per control point (60 Hz at dt = 1/240)
IK_STRIDE = 2  # control points per IK solve
IK_PASSES = 6  # IK restarts at most; most poses converge in one


class PlanningError(RuntimeError):
    """A motion could not be planned; ``reason`` goes into the episode record."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


def down_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """Gripper pointing straight down, its x axis (along a held handle) at heading ``yaw``."""
    return p.getQuaternionFromEuler([np.pi, 0.0, yaw])


@dataclass(frozen=True)
class Waypoint:
    """A grasp-frame target: position, heading, and the speed (m/s) to travel there."""

    position: np.ndarray
    yaw: float
    speed: float


class Kinematics:
    """A Panda on its own DIRECT client, used only for IK and FK checks."""

    def __init__(self) -> None:
        self.client = p.connect(p.DIRECT)
        p.setAdditionalSearchPath(DATA_PATH, physicsClientId=self.client)
        self.robot = p.loadURDF("franka_panda/panda.urdf", useFixedBase=True,
                                flags=p.URDF_IGNORE_VISUAL_SHAPES, physicsClientId=self.client)

    def set(self, q: np.ndarray) -> None:
        # IK returns every movable joint (arm, then fingers); the arm's come first
        for j, value in zip(ARM_JOINTS, q, strict=False):
            p.resetJointState(self.robot, j, float(value), physicsClientId=self.client)

    def fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self.set(q)
        state = p.getLinkState(self.robot, GRASP_LINK, computeForwardKinematics=True, physicsClientId=self.client)
        return np.array(state[4]), np.array(state[5])

    def ik(self, seed: np.ndarray, position: np.ndarray, quaternion) -> tuple[np.ndarray, float, float]:
        """Joint angles for the grasp frame, seeded at ``seed``; returns (q, position error, angle error)."""
        self.set(seed)
        q = np.array(seed, dtype=float)
        for _ in range(IK_PASSES):  # restarts from the last answer sharpen it near the workspace edge
            sol = p.calculateInverseKinematics(
                self.robot, GRASP_LINK, list(position), list(quaternion),
                lowerLimits=list(LOWER) + [0, 0], upperLimits=list(UPPER) + [0.04, 0.04],
                jointRanges=list(UPPER - LOWER) + [0.04, 0.04], restPoses=list(q) + [0.02, 0.02],
                maxNumIterations=50, residualThreshold=1e-5, physicsClientId=self.client)
            q = np.clip(np.array(sol[:7]), LOWER, UPPER)
            self.set(q)
            pos, orn = self.fk(q)
            err = float(np.linalg.norm(pos - position))
            if err < 1e-4:
                break
        angle = _angle_between(orn, quaternion)
        return q, err, angle


def wrap_angle(a: float) -> float:
    """Angle in (-pi, pi]."""
    return float(np.arctan2(np.sin(a), np.cos(a)))


def wrist_angle(position: np.ndarray, yaw: float) -> float:
    """Joint 7 for a downward gripper at ``position`` with heading ``yaw``: q7 = pi/4 + q1 - yaw."""
    return float(np.pi / 4 + np.arctan2(position[1], position[0]) - yaw)


def choose_grasp_yaw(position: np.ndarray, yaw: float, turn: float = 0.0,
                     end_position: np.ndarray | None = None) -> float:
    """The equivalent grasp heading (yaw or yaw + pi) that keeps joint 7 furthest from its limits.

    The two fingers are mirror images, so an empty gripper at yaw and at yaw + pi is the same
    grasp. Once it holds a tool that freedom is gone: the wrist must then turn by ``turn``
    exactly. So the choice is made at the grasp, for both the grasp and the end of the motion.
    """
    end = position if end_position is None else end_position
    best, best_margin = yaw, -np.inf
    for candidate in (yaw, yaw + np.pi, yaw - np.pi):
        q_start = wrist_angle(position, candidate)
        q_end = wrist_angle(end, candidate + turn)
        margin = min(UPPER[6] - max(q_start, q_end), min(q_start, q_end) - LOWER[6])
        if margin > best_margin:
            best, best_margin = candidate, margin
    return float(best)


def wrist_seed(position: np.ndarray, yaw: float) -> np.ndarray:
    """An IK seed with joints 1 and 7 set from the pose; PyBullet's local IK stalls when the
    seed sits on the wrong side of a joint limit."""
    seed = REST.copy()
    seed[0] = float(np.arctan2(position[1], position[0]))
    seed[6] = np.clip(wrist_angle(position, yaw), LOWER[6], UPPER[6])
    return seed


def _angle_between(q1, q2) -> float:
    dot = abs(float(np.dot(q1, q2)))
    return 2.0 * float(np.arccos(min(1.0, dot)))


_KINEMATICS: Kinematics | None = None


def kinematics() -> Kinematics:
    """The process-wide kinematics client (created on first use)."""
    global _KINEMATICS
    if _KINEMATICS is None:
        _KINEMATICS = Kinematics()
    return _KINEMATICS


class Panda:
    """A fixed-base Panda at the world origin with position-controlled arm and gear-tied fingers.

    Args:
        sim: the world.
        visual: load the meshes for pictures; the default leaves them out, because PyBullet's
            software renderer pays for every visual shape in the scene even outside the view.
    """

    def __init__(self, sim: Sim, visual: bool = False) -> None:
        self.sim = sim
        flags = p.URDF_ENABLE_CACHED_GRAPHICS_SHAPES | (0 if visual else p.URDF_IGNORE_VISUAL_SHAPES)
        self.body = sim.load_urdf("robot", "franka_panda/panda.urdf", useFixedBase=True, flags=flags)
        gear = p.createConstraint(self.body, 9, self.body, 10, p.JOINT_GEAR, [1, 0, 0], [0, 0, 0], [0, 0, 0],
                                  physicsClientId=sim.client)
        p.changeConstraint(gear, gearRatio=-1, erp=0.1, maxForce=50, physicsClientId=sim.client)
        self.q_command = HOME.copy()
        self.finger_target = FINGER_OPEN
        self.pose_command: tuple[np.ndarray, float] | None = None
        self.yaw_offset = 0.0
        self.reset_joints(HOME)

    # -- state ----------------------------------------------------------------------------------
    def reset_joints(self, q: np.ndarray, finger: float = FINGER_OPEN) -> None:
        """Teleport the arm (only for free-space set-up moves, never during contact)."""
        for j, value in zip(ARM_JOINTS, q, strict=False):  # q may also hold the finger joints
            p.resetJointState(self.body, j, float(value), physicsClientId=self.sim.client)
        for j in FINGER_JOINTS:
            p.resetJointState(self.body, j, finger, physicsClientId=self.sim.client)
        self.q_command = np.array(q, dtype=float)
        self.q_planned = self.q_command.copy()
        self.finger_target = finger
        self._command()

    def reset_to(self, position: np.ndarray, yaw: float, finger: float = FINGER_OPEN, *, turn: float = 0.0,
                 end_position: np.ndarray | None = None) -> None:
        """Teleport the empty gripper to a pose (free space only: the set-up move before a grasp).

        ``turn`` and ``end_position`` describe the motion that will follow with the tool held;
        they pick which of the two equivalent grasp headings to use (:func:`choose_grasp_yaw`).
        Later waypoint headings are given in the caller's convention; the difference is kept in
        ``yaw_offset``.
        """
        position = np.asarray(position, dtype=float)
        chosen = choose_grasp_yaw(position, yaw, turn, end_position)
        self.yaw_offset = chosen - yaw
        self.reset_joints(self.solve(position, chosen, wrist_seed(position, chosen)), finger)
        self.pose_command = (position, chosen)

    def joints(self) -> np.ndarray:
        states = p.getJointStates(self.body, ARM_JOINTS, physicsClientId=self.sim.client)
        return np.array([s[0] for s in states])

    def finger_width(self) -> float:
        states = p.getJointStates(self.body, FINGER_JOINTS, physicsClientId=self.sim.client)
        return float(states[0][0] + states[1][0])

    def grasp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        state = p.getLinkState(self.body, GRASP_LINK, computeForwardKinematics=True, physicsClientId=self.sim.client)
        return np.array(state[4]), np.array(state[5])

    def _command(self) -> None:
        p.setJointMotorControlArray(self.body, ARM_JOINTS, p.POSITION_CONTROL, targetPositions=list(self.q_command),
                                    forces=list(ARM_FORCES), physicsClientId=self.sim.client)
        p.setJointMotorControlArray(self.body, FINGER_JOINTS, p.POSITION_CONTROL,
                                    targetPositions=[self.finger_target] * 2, forces=[FINGER_FORCE] * 2,
                                    physicsClientId=self.sim.client)

    # -- planning -------------------------------------------------------------------------------
    def solve(self, position: np.ndarray, yaw: float, seed: np.ndarray | None = None) -> np.ndarray:
        """IK for one grasp-frame pose, checked by FK; raises PlanningError when out of reach."""
        with self.sim.timed("ik"):
            q, err, angle = kinematics().ik(self.q_command if seed is None else seed, np.asarray(position),
                                            down_quaternion(yaw))
        if err > IK_TOLERANCE or angle > IK_ANGLE_TOLERANCE:
            raise PlanningError("ik_unreachable", f"pose {np.round(position, 3).tolist()} yaw {yaw:.2f} "
                                f"missed by {err * 1000:.1f} mm / {np.rad2deg(angle):.1f} deg")
        return q

    def plan(self, waypoints: list[Waypoint], start: tuple[np.ndarray, float] | None = None) -> list[np.ndarray]:
        """Joint targets at the control rate along straight lines through ``waypoints``.

        Plans chain: each starts where the previous plan (or :meth:`reset_to`) ended, so a whole
        action can be planned, and rejected, before anything moves.
        """
        if start is None:
            if self.pose_command is None:
                raise PlanningError("no_start_pose", "reset_to() a pose before planning")
            start = self.pose_command
        pos, yaw = np.asarray(start[0], dtype=float), float(start[1])
        seed = self.q_planned.copy()
        targets: list[np.ndarray] = []
        dt = CONTROL_STEPS * self.sim.timestep
        for wp in waypoints:
            goal = np.asarray(wp.position, dtype=float)
            dyaw = wrap_angle(wp.yaw + self.yaw_offset - yaw)
            # the wrist turns at most ~1.5 rad/s; distance alone would let it spin in one step
            duration = max(np.linalg.norm(goal - pos) / wp.speed, abs(dyaw) / 1.5, dt)
            count = int(np.ceil(duration / dt))
            # IK at every other control point; the points between are joint-space midpoints,
            # which stay within a fraction of a millimetre of the line at these speeds
            previous, last = seed, 0
            for k in range(1, count + 1):
                if k % IK_STRIDE and k != count:
                    continue
                s = k / count
                seed = self.solve(pos + s * (goal - pos), yaw + s * dyaw, seed)
                targets.extend(previous + (seed - previous) * (j - last) / (k - last) for j in range(last + 1, k))
                targets.append(seed)
                previous, last = seed, k
            pos, yaw = goal, yaw + dyaw
        self.pose_command = (pos, yaw)
        self.q_planned = seed.copy()
        return targets

    # -- execution ------------------------------------------------------------------------------
    def follow(self, targets: list[np.ndarray], until=None) -> bool:
        """Track planned joint targets; stops early (returning True) when ``until()`` is true."""
        for q in targets:
            self.q_command = q
            self._command()
            self.sim.step(CONTROL_STEPS)
            if until is not None and until():
                return True
        return False

    def move(self, waypoints: list[Waypoint], until=None, settle_steps: int = 12) -> bool:
        stopped = self.follow(self.plan(waypoints), until)
        self.sim.step(settle_steps)
        return stopped

    def gripper(self, closed: bool, steps: int = 60) -> None:
        self.finger_target = 0.0 if closed else FINGER_OPEN
        self._command()
        self.sim.step(steps)
