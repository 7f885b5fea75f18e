"""The gymnasium environment: one Panda, one task, one tool, one action per episode.

An episode:

1. ``reset`` rebuilds the world from nothing (bit-exact replays need a fresh world or a
   ``restoreState`` before *every* rollout), drops the tool at a random pose in the spawn region,
   lets it settle and captures its point cloud from the top-down camera.
2. ``step(action)`` runs the one action: a top-down grasp (x, y, z, yaw), a lift, and the
   task's motion template that brings the grasp point to the final planar pose (x_T, theta_T)
   and then strikes / sweeps / pokes / pulls along the task's force direction; then a short
   lift that tells whether the tool is still held.

The whole motion is planned (inverse kinematics, checked by forward kinematics) before anything
moves; an unreachable pose fails the episode with ``failure="ik_unreachable"``. Every mishap is a
recorded outcome, never an exception: see :data:`FAILURES`. From the grasp descent to the end
of the final lift the task's no-touch rule watches every physics step (:mod:`keto.tasks.base`):
success comes from the tool alone.

Observation: ``points`` (1024 x 3 world-frame tool cloud), ``target`` and ``receiver`` (the
task's environment keypoints). Action (7 numbers): grasp x, y, z, yaw, then x_T, y_T, theta_T.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from keto.sim.camera import NUM_POINTS, Camera, CameraConfig
from keto.sim.pybullet import Sim, p
from keto.sim.robot import FINGER_JOINTS, Panda, PlanningError, Waypoint
from keto.sim.tool_body import spawn_tool, tool_frame_pose
from keto.tasks import TASKS, Measurement, make_task
from keto.tasks.contacts import ContactMonitor
from keto.tools.generator import BUILTIN_SETS, builtin_set
from keto.tools.model import Tool

TABLE_TOP = 0.0
SPAWN_CENTRE = np.array([0.45, -0.22])
SPAWN_JITTER = 0.03
MIN_PIXELS = 100
GRASP_APPROACH = 0.06  # the hand starts this far above the grasp
LIFT_HEIGHT = 0.16
FINAL_LIFT = 0.05
#: every value ``failure`` can take in an episode record; when several apply the first in this
#: order wins (``error`` is the runner's: an exception inside one episode)
FAILURES = ("spawn_failed", "invalid_action", "no_action", "ik_unreachable", "grasp_failed", "robot_contact",
            "object_toppled", "tool_dropped", "task_failed", "error")
#: what every episode measures whatever the task (the task adds its own, see ``Task.all_measurements``);
#: an episode that did not get as far as measuring one holds None there
EPISODE_MEASUREMENTS: tuple[Measurement, ...] = (
    Measurement("goal", dtype="bool"),  # the task's own goal check, whatever the rules said
    Measurement("held", dtype="bool"),  # the tool still in the hand after the final lift
    Measurement("slip"),  # m, the tool's shift in the hand from just after the grasp to the end
    Measurement("slip_angle"),  # degrees, the tool's turn in the hand over the same interval
    Measurement("detail", dtype="str"),
)
ACTION_LOW = np.array([0.0, -0.7, -0.05, -2 * np.pi, -0.2, -0.9, -2 * np.pi], dtype=np.float32)
ACTION_HIGH = np.array([1.0, 0.7, 0.2, 2 * np.pi, 1.2, 0.9, 2 * np.pi], dtype=np.float32)


def resolve_tool_list(tools: str | Sequence[Tool]) -> tuple[Tool, ...]:
    if isinstance(tools, str):
        if tools in BUILTIN_SETS:
            return builtin_set(tools)
        from keto.tools.spec import resolve_tools

        return resolve_tools(tools)
    tools = tuple(tools)
    if not tools:
        raise ValueError("the tool list is empty")
    return tools


def measurements(task: str) -> tuple[Measurement, ...]:
    """Everything an episode of ``task`` measures besides success, grasp and failure: the
    episode's own measurements, then the task's. Records and datasets keep exactly these."""
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r} (expected one of {', '.join(TASKS)})")
    return EPISODE_MEASUREMENTS + TASKS[task].all_measurements()


class KetoEnv(gym.Env):
    """One task with a Franka Panda and a set of tools.

    Args:
        task: ``hammer``, ``push``, ``reach`` or ``pull``.
        tools: a tool spec (built-in set name or folder) or a sequence of tools.
        layout: ``fixed`` (the paper's protocol) or ``random``.
        camera: the top-down camera; :class:`CameraConfig` defaults.
        render_mode: ``rgb_array`` renders a view of the scene with the robot.
        visual: give every body its visual shapes (slower renders; set for pictures and videos).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, task: str = "hammer", tools: str | Sequence[Tool] = "test/hammer", layout: str = "fixed",
                 camera: CameraConfig | None = None, render_mode: str | None = None, visual: bool = False) -> None:
        self.task = make_task(task, layout)
        self.tools = resolve_tool_list(tools)
        self.camera_config = camera or CameraConfig()
        self.render_mode = render_mode
        self.visual = visual or render_mode is not None
        self.sim = Sim()
        self.observation_space = gym.spaces.Dict({
            "points": gym.spaces.Box(-2.0, 2.0, (NUM_POINTS, 3), np.float32),
            "target": gym.spaces.Box(-2.0, 2.0, (3,), np.float32),
            "receiver": gym.spaces.Box(-2.0, 2.0, (3,), np.float32),
        })
        self.action_space = gym.spaces.Box(ACTION_LOW, ACTION_HIGH, dtype=np.float32)
        self.tool: Tool | None = None
        self._obs: dict[str, np.ndarray] | None = None
        self._outcome: dict[str, Any] = {}

    # -- gym API ----------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        rng = self.np_random
        options = options or {}
        index = options.get("tool_index")
        index = int(rng.integers(len(self.tools))) if index is None else int(index) % len(self.tools)
        self.tool_index = index
        self.tool = self.tools[index]
        sim = self.sim
        sim.reset()
        sim.timings.clear()
        sim.create_box("table", (0.75, 0.8, 0.05), (0.45, 0.0, TABLE_TOP - 0.05), friction=1.0,
                       visual=self.visual, color=(0.85, 0.85, 0.8, 1))
        self.robot = Panda(sim, visual=self.visual)
        self.task.build(sim, rng)
        self._outcome = {"failure": None, "grasped": False, "stepped": False, "acted": False, "detail": ""}
        position = np.append(SPAWN_CENTRE + rng.uniform(-SPAWN_JITTER, SPAWN_JITTER, 2), TABLE_TOP + 0.003)
        yaw = float(rng.uniform(-np.pi, np.pi))
        body = spawn_tool(sim, self.tool, position, yaw, visual=True)
        self._settle(body)
        camera = Camera(sim, self.camera_config)
        points, pixels = camera.tool_cloud(body, rng)
        tool_z = self.sim.pose("tool")[0][2]
        if pixels < MIN_PIXELS or tool_z < TABLE_TOP - 0.05:
            self._outcome["failure"] = "spawn_failed"
            points = np.zeros((NUM_POINTS, 3)) if pixels == 0 else points
        target, receiver = self.task.keypoints()
        self._obs = {"points": points.astype(np.float32), "target": target.astype(np.float32),
                     "receiver": receiver.astype(np.float32)}
        info = {"tool": self.tool.name, "tool_index": index, "pixels": pixels}
        return self._copy_obs(), info

    def step(self, action):
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        self._act(np.asarray(action, dtype=np.float64))
        result = self.evaluate()
        obs = self._copy_obs()
        self._obs = None  # one action per episode
        return obs, float(result["success"]), True, False, result

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from keto.sim.camera import Camera

        view = CameraConfig(target=(0.55, -0.05, 0.0), height=1.3, width=320, height_px=320, fov=45.0, far=2.0)
        return Camera(self.sim, view).render()[0]

    def close(self) -> None:
        self.sim.close()

    # -- privileged state (for the oracle and tests only) -------------------------------------------
    def privileged(self) -> dict[str, Any]:
        """Ground truth a real robot would not have: the tool's parts and its settled pose."""
        pos, orn = tool_frame_pose(self.sim, self.sim.body("tool"))
        return {"tool": self.tool, "tool_position": pos, "tool_quaternion": orn, "task": self.task}

    # -- the single source of success -----------------------------------------------------------------
    def evaluate(self) -> dict[str, Any]:
        """The episode's outcome: ``success``, ``grasped``, ``failure`` and every measurement of
        :func:`measurements`, None where the episode did not get as far as measuring it (the
        task's measurements, ``goal``, ``held`` and slip before the tool acted; the contact
        measurements before the robot moved).

        ``failure`` is the first reason that applies, in the order of :data:`FAILURES`.
        """
        state = self._outcome
        out: dict[str, Any] = dict.fromkeys(m.name for m in measurements(self.task.name))
        out.update({k: v for k, v in state.items() if k in out})
        task = self.task.evaluate() if state["acted"] else {}
        rules = self.task.rules()
        out.update({k: v for k, v in {**rules, **task}.items() if k != "failure"})
        goal, held = bool(task.get("goal", False)), bool(state.get("held", False))
        if state["acted"]:
            out.update(goal=goal, held=held)
        if state["failure"] is not None:
            failure = state["failure"]
        elif not state["stepped"]:
            failure = "no_action"
        else:
            failure = rules.get("failure") or task.get("failure")
        if failure is None and not held:
            failure = "tool_dropped"
        if failure is None and not goal:
            failure = "task_failed"
        out.update(success=failure is None, grasped=bool(state["grasped"]), failure=failure)
        return out

    # -- internals ------------------------------------------------------------------------------------
    def _copy_obs(self) -> dict[str, np.ndarray]:
        assert self._obs is not None
        return {k: v.copy() for k, v in self._obs.items()}

    def _settle(self, body: int, max_steps: int = 480) -> None:
        still = 0
        for _ in range(max_steps // 8):
            self.sim.step(8)
            lin, ang = self.sim.velocity(body)
            still = still + 1 if np.linalg.norm(lin) < 0.005 and np.linalg.norm(ang) < 0.05 else 0
            if still >= 3:
                return

    def _held(self) -> bool:
        robot, tool = self.sim.body("robot"), self.sim.body("tool")
        both = all(p.getContactPoints(robot, tool, linkIndexA=j, physicsClientId=self.sim.client)
                   for j in FINGER_JOINTS)
        return bool(both) and not self.sim.in_contact("tool", "table")

    def _tool_in_hand(self) -> np.ndarray:
        hand_pos, hand_orn = self.robot.grasp_pose()
        tool_pos, tool_orn = tool_frame_pose(self.sim, self.sim.body("tool"))
        inv = p.invertTransform(hand_pos.tolist(), hand_orn.tolist())
        rel_pos, rel_orn = p.multiplyTransforms(inv[0], inv[1], tool_pos.tolist(), tool_orn.tolist())
        return np.concatenate([rel_pos, rel_orn])

    def _act(self, action: np.ndarray) -> None:
        out = self._outcome
        out["stepped"] = True
        if out["failure"] is not None:
            return
        if action.shape != (7,) or not np.all(np.isfinite(action)):
            out["failure"] = "invalid_action"
            return
        grasp, grasp_yaw = action[:3], float(action[3])
        final_xy, final_yaw = action[4:6], float(action[6])
        robot, task = self.robot, self.task
        grasp_height = float(grasp[2] - TABLE_TOP)
        lifted = grasp + np.array([0.0, 0.0, LIFT_HEIGHT - grasp[2]])
        try:
            turn = float(np.arctan2(np.sin(final_yaw - grasp_yaw), np.cos(final_yaw - grasp_yaw)))
            robot.reset_to(grasp + np.array([0.0, 0.0, GRASP_APPROACH]), grasp_yaw, turn=turn,
                           end_position=np.append(final_xy, grasp[2]))
            descend = robot.plan([Waypoint(grasp, grasp_yaw, 0.25)])
            lift = robot.plan([Waypoint(lifted, grasp_yaw, 0.4)])
            *approach_path, stroke_path = task.waypoints(final_xy, final_yaw, grasp_height)
            approach = robot.plan(approach_path)
            stroke = robot.plan([stroke_path])
            end_pos, _ = robot.pose_command
            back = end_pos - task.withdraw * task.frame.direction()
            # planned in two parts for the phases; the plans chain, so the joint targets are
            # those of one plan through both waypoints
            retreat = robot.plan([Waypoint(back, grasp_yaw + turn, 0.3)])
            final_lift = robot.plan([Waypoint(back + np.array([0.0, 0.0, FINAL_LIFT]), grasp_yaw + turn, 0.3)])
        except PlanningError as err:
            out["failure"] = err.reason
            out["detail"] = str(err)
            return
        contacts = task.watch(robot.body, self.sim.body("tool"))
        try:
            self._run(descend, lift, approach, stroke, retreat, final_lift, contacts)
        finally:
            task.unwatch()

    def _run(self, descend: list, lift: list, approach: list, stroke: list, retreat: list, final_lift: list,
             contacts: ContactMonitor) -> None:
        """Execute the planned action, telling the contact monitor which phase each step is in."""
        out, sim, robot, task = self._outcome, self.sim, self.robot, self.task
        contacts.phase = "grasp"
        robot.follow(descend)
        robot.gripper(closed=True, steps=48)  # the fingers close at 0.2 m/s: 4 cm in 0.2 s
        contacts.phase = "lift"
        robot.follow(lift)
        sim.step(12)
        out["grasped"] = self._held()
        if not out["grasped"]:
            out["failure"] = "grasp_failed"
            return
        in_hand = self._tool_in_hand()
        task.start_action()
        sim.step_callbacks.append(task.on_step)
        out["acted"] = True
        contacts.phase = "approach"
        robot.follow(approach)
        # the task's physics settings (the peg's stick-slip needs 200 solver iterations) only
        # while the tool acts: they cost 3x per step
        sim.configure(task.timestep, task.solver_iterations)
        contacts.phase = "stroke"
        robot.follow(stroke)
        contacts.phase = "settle"
        sim.step(30)  # let the objects come to rest before leaving
        contacts.phase = "retreat"
        robot.follow(retreat)
        contacts.phase = "final_lift"
        robot.follow(final_lift)
        sim.step(12)
        sim.step_callbacks.remove(task.on_step)
        out["held"] = self._held()
        now = self._tool_in_hand()
        out["slip"] = float(np.linalg.norm(now[:3] - in_hand[:3]))
        # the turn between the two hand-frame orientations of the tool
        dot = min(1.0, abs(float(np.dot(now[3:], in_hand[3:]))))
        out["slip_angle"] = float(np.degrees(2.0 * np.arccos(dot)))
