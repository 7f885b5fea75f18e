"""What every tool task provides, and the frame its layout is written in.

A task owns its scene objects, its two environment keypoints (the target point x_t where the
tool must touch and the receiver point x_r, with x_r - x_t the direction of the wanted force),
its motion template, per-step physics hooks and one ``evaluate()`` dict that is the only source
of success.

Layouts are written in a *task frame*: origin at the target point on the table, +x along the
force direction. With ``layout="fixed"`` (the paper's protocol) the task frame sits at the
task's nominal pose; ``layout="random"`` shifts it by up to 2 cm and turns it by up to 10 degrees.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from keto.sim.pybullet import Sim, p
from keto.sim.robot import Waypoint

LAYOUTS = ("fixed", "random")


@dataclass(frozen=True)
class Measurement:
    """One number (or fixed-size array of numbers) a task reports about an episode.

    Records keep it as JSON; datasets store it as an array of ``shape`` per episode (NaN where an
    episode did not measure it), so nothing a task measures is lost on the way to a dataset.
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
    #: physics settings while the tool acts (the world runs at PyBullet's defaults before that)
    timestep: float = 1 / 240
    solver_iterations: int = 50

    def __init__(self, layout: str = "fixed") -> None:
        if layout not in LAYOUTS:
            raise ValueError(f"unknown layout {layout!r} (expected one of {', '.join(LAYOUTS)})")
        self.layout = layout
        self.sim: Sim | None = None
        self.frame = Frame(np.array(self.origin, dtype=float), self.heading)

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

    # -- per step and outcome ---------------------------------------------------------------------
    def on_step(self) -> None:
        """Called before every physics step of the action (stick-slip, contact monitors)."""

    def start_action(self) -> None:
        """Called once when the robot starts its task motion (after the grasp and lift)."""

    @abstractmethod
    def evaluate(self) -> dict:
        """Task-specific outcome: must contain ``goal`` (bool) and may add measurements and a
        ``failure`` reason (e.g. ``"collision"``) that overrides a plain ``"task_failed"``."""

    # -- helpers ----------------------------------------------------------------------------------
    def along(self, displacement: np.ndarray) -> float:
        """Displacement projected on the force direction."""
        return float(np.dot(displacement[:2], self.frame.direction()[:2]))
