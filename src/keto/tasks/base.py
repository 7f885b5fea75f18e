"""What every tool task provides, and the frame its layout is written in.

A task owns its scene objects, its two environment keypoints (the target point x_t where the
tool must touch and the receiver point x_r, with x_r - x_t the direction of the wanted force),
its motion template, per-step physics hooks and one ``evaluate()`` dict with its goal check.

**The no-touch rule, shared by every task.** A task names its ``fixtures``, the bodies the robot
must never touch, and its ``objects``, the things the tool should move. From the start of the
robot's motion (the grasp descent) to the end of the episode (after the final lift), any contact
of any robot link with any link of a fixture fails the episode as ``robot_contact``; the record
keeps the first such contact's robot link, what it touched and the phase (``contact_link``,
``contact_body``, ``contact_phase``). Over the same interval the record counts, per object, the
physics steps the tool and the robot touched it (``tool_contact_steps``, ``robot_contact_steps``)
and measures its planar displacement (``object_moved``). See :mod:`keto.tasks.contacts`.

Layouts are written in a *task frame*: origin at the target point on the table, +x along the
force direction. With ``layout="fixed"`` (the paper's protocol) the task frame sits at the
task's nominal pose; ``layout="random"`` shifts it by up to 2 cm and turns it by up to 10 degrees.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

import numpy as np

from keto.sim.pybullet import Sim, p
from keto.sim.robot import Waypoint
from keto.tasks.contacts import ContactMonitor, Part

LAYOUTS = ("fixed", "random")


@dataclass(frozen=True)
class Measurement:
    """One number (or fixed-size array of numbers) a task reports about an episode.

    Records keep it as JSON (None where an episode did not get as far as measuring it); datasets
    store it as an array of ``shape`` per episode (a fill value for None, see
    :mod:`keto.data.schema`), so nothing a task measures is lost on the way to a dataset.
    """

    name: str
    shape: tuple[int, ...] = ()
    dtype: str = "float64"
CARRY_HEIGHT = 0.16  # grasp-frame height for moves above the scene


@dataclass(frozen=True)
class Frame:
    """A planar frame: origin (x, y) on the table and heading ``yaw``."""

    origin: np.ndarray
    yaw: float

    def point(self, x: float, y: float, z: float) -> np.ndarray:
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.array([self.origin[0] + c * x - s * y, self.origin[1] + s * x + c * y, z])

    def direction(self) -> np.ndarray:
        return np.array([np.cos(self.yaw), np.sin(self.yaw), 0.0])

    def quaternion(self) -> tuple[float, float, float, float]:
        return p.getQuaternionFromEuler([0, 0, self.yaw])


class Task(ABC):
    """One tool-use task. Subclasses set the class constants and implement the abstract hooks."""

    name: str = ""
    #: nominal task frame: target point on the table (x, y) and force heading
    origin: tuple[float, float] = (0.7, 0.1)
    heading: float = 0.0
    #: height of the tool's resting plane above the table while it acts
    tool_height: float = 0.01
    #: how far the tool backs out along the force direction before the final lift
    withdraw: float = 0.0
    #: what ``evaluate()`` measures besides ``goal`` and ``failure`` (one entry per key it returns)
    measurements: tuple[Measurement, ...] = ()
    #: sim body names the robot must never touch, any link of them (the no-touch rule)
    fixtures: tuple[str, ...] = ()
    #: what the tool should move; per-object measurements follow this order
    objects: tuple[str, ...] = ()
    #: physics settings while the tool acts (the world runs at PyBullet's defaults before that)
    timestep: float = 1 / 240
    solver_iterations: int = 50

    def __init__(self, layout: str = "fixed") -> None:
        if layout not in LAYOUTS:
            raise ValueError(f"unknown layout {layout!r} (expected one of {', '.join(LAYOUTS)})")
        self.layout = layout
        self.sim: Sim | None = None
        self.frame = Frame(np.array(self.origin, dtype=float), self.heading)
        self.contacts: ContactMonitor | None = None
        self._watch_start: list[np.ndarray] = []

    @classmethod
    def rule_measurements(cls) -> tuple[Measurement, ...]:
        """What the no-touch rule records for every task (per-object entries sized by ``objects``)."""
        n = len(cls.objects)
        return (Measurement("contact_link", dtype="str"), Measurement("contact_body", dtype="str"),
                Measurement("contact_phase", dtype="str"),
                Measurement("tool_contact_steps", (n,), "int64"), Measurement("robot_contact_steps", (n,), "int64"),
                Measurement("object_moved", (n,)))

    @classmethod
    def all_measurements(cls) -> tuple[Measurement, ...]:
        """The rule's measurements, then the task's own: everything the task part of a record holds."""
        return cls.rule_measurements() + cls.measurements

    # -- scene ----------------------------------------------------------------------------------
    def build(self, sim: Sim, rng: np.random.Generator) -> None:
        """Create the task objects for one episode (the world is freshly reset)."""
        self.sim = sim
        origin = np.array(self.origin, dtype=float)
        yaw = self.heading
        if self.layout == "random":
            origin = origin + rng.uniform(-0.02, 0.02, 2)
            yaw = yaw + rng.uniform(-1, 1) * np.deg2rad(10)
        self.frame = Frame(origin, yaw)
        self.contacts = None
        self._watch_start = []
        self._start = None
        self.load_scene(sim)

    @abstractmethod
    def load_scene(self, sim: Sim) -> None:
        """Create the objects in ``self.frame``."""

    def target_height(self) -> float:
        """Height of the target point (where on the objects the tool should touch)."""
        return self.tool_height + 0.01

    def keypoints(self) -> tuple[np.ndarray, np.ndarray]:
        """(target point x_t, receiver point x_r), world frame; x_r - x_t is the force direction."""
        target = self.frame.point(0.0, 0.0, self.target_height())
        return target, target + 0.1 * self.frame.direction()

    # -- motion ---------------------------------------------------------------------------------
    @abstractmethod
    def stroke(self) -> tuple[float, float, float]:
        """(start, end, speed): the acting stroke along the force direction.

        ``start`` and ``end`` are offsets (m) of the grasp point from its final position x_T,
        ``speed`` is in m/s.
        """

    def waypoints(self, final_xy: np.ndarray, final_yaw: float, grasp_height: float) -> list[Waypoint]:
        """The motion template from the carried tool to the end of the action.

        The last waypoint is the acting stroke; the ones before it are the approach.

        Args:
            final_xy: x_T, where the grasp point is when the function point is on the target.
            final_yaw: theta_T, the gripper heading there.
            grasp_height: height of the grasp point above the tool's resting plane.
        """
        start, end, speed = self.stroke()
        direction = self.frame.direction()
        z = self.tool_height + grasp_height
        pre = np.append(final_xy, 0.0) + start * direction
        post = np.append(final_xy, 0.0) + end * direction
        return [
            Waypoint(np.array([pre[0], pre[1], CARRY_HEIGHT]), final_yaw, 0.6),
            Waypoint(np.array([pre[0], pre[1], z]), final_yaw, 0.35),
            Waypoint(np.array([post[0], post[1], z]), final_yaw, speed),
        ]

    # -- the no-touch rule -------------------------------------------------------------------------
    def object_part(self, name: str) -> Part:
        """The body and link of task object ``name`` (a body's base unless a task says otherwise)."""
        assert self.sim is not None
        return Part(name, self.sim.body(name))

    def watch(self, robot: int, tool: int) -> ContactMonitor:
        """Start the no-touch rule and the contact counts; the caller sets ``phase`` on the monitor."""
        sim = self.sim
        assert sim is not None
        parts = [self.object_part(n) for n in self.objects]
        fixtures = {sim.body(n): n for n in self.fixtures}
        self.contacts = ContactMonitor(sim, robot, tool, fixtures, parts)
        self._watch_start = [part.position(sim) for part in parts]
        sim.after_step_callbacks.append(self.contacts)
        return self.contacts

    def unwatch(self) -> None:
        """Stop watching (the counts and the first contact stay)."""
        if self.sim is not None and self.contacts in self.sim.after_step_callbacks:
            self.sim.after_step_callbacks.remove(self.contacts)

    def rules(self) -> dict[str, Any]:
        """The rule's measurements (none before :meth:`watch`; ``""`` contact fields: no contact)
        and, when the robot touched a fixture, ``failure="robot_contact"``."""
        monitor = self.contacts
        if monitor is None:
            return {}
        assert self.sim is not None
        out: dict[str, Any] = {"contact_link": "", "contact_body": "", "contact_phase": "",
                               "tool_contact_steps": monitor.tool_steps.tolist(),
                               "robot_contact_steps": monitor.robot_steps.tolist(),
                               "object_moved": [float(np.linalg.norm((part.position(self.sim) - start)[:2]))
                                                for part, start in zip(monitor.objects, self._watch_start, strict=True)]}
        if monitor.first is not None:
            out.update(contact_link=monitor.first.link, contact_body=monitor.first.body,
                       contact_phase=monitor.first.phase, failure="robot_contact")
        return out

    # -- per step and outcome ---------------------------------------------------------------------
    def on_step(self) -> None:  # noqa: B027 (an optional hook: most tasks need none)
        """Called before every physics step of the action (the hammer's stick-slip peg)."""

    def start_action(self) -> None:  # noqa: B027 (an optional hook)
        """Called once when the robot starts its task motion (after the grasp and lift)."""

    @abstractmethod
    def evaluate(self) -> dict:
        """The task's own goal check, called only after the robot acted: ``goal`` (bool), every
        entry of ``measurements``, and optionally a ``failure`` reason of the task's own rules
        (e.g. ``"object_toppled"``), which ranks after ``robot_contact`` and before
        ``tool_dropped`` and ``task_failed``."""

    # -- helpers ----------------------------------------------------------------------------------
    def along(self, displacement: np.ndarray) -> float:
        """Displacement projected on the force direction."""
        return float(np.dot(displacement[:2], self.frame.direction()[:2]))
