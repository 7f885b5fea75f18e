"""A thin wrapper that owns one headless PyBullet client.

Everything in keto talks to PyBullet through a :class:`Sim`: it holds the client id, names the
bodies it created, runs per-step callbacks (a task's stick-slip peg before each step, contact
monitors after it) and counts where wall time goes (physics, rendering, inverse kinematics,
monitors) for the benchmarks.

Only ``DIRECT`` mode is used: keto runs headless on laptops and clusters alike.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections import defaultdict
from collections.abc import Callable, Iterator

with contextlib.suppress(OSError):
    # PyBullet prints its build banner on stderr at import; keep keto's output clean.
    _saved = os.dup(2)
    _null = os.open(os.devnull, os.O_WRONLY)
    os.dup2(_null, 2)
try:
    import pybullet as p
    import pybullet_data
finally:
    with contextlib.suppress(NameError, OSError):
        os.dup2(_saved, 2)
        os.close(_saved)
        os.close(_null)

DATA_PATH = pybullet_data.getDataPath()


class Sim:
    """One PyBullet physics client in DIRECT mode.

    Args:
        timestep: physics step in seconds.
        solver_iterations: constraint solver iterations per step.
    """

    def __init__(self, timestep: float = 1 / 240, solver_iterations: int = 50) -> None:
        self.client = p.connect(p.DIRECT)
        self.timestep = timestep
        self.solver_iterations = solver_iterations
        self.bodies: dict[str, int] = {}
        self.step_callbacks: list[Callable[[], None]] = []
        #: run after every step: they see the contacts that step produced
        self.after_step_callbacks: list[Callable[[], None]] = []
        #: physics steps since the last reset per (timestep, solver iterations): what a bare
        #: stepping loop must repeat to be the episode's physics floor (``keto bench``)
        self.step_counts: dict[tuple[float, int], int] = defaultdict(int)
        self.timings: dict[str, float] = defaultdict(float)
        self.base_settings = (timestep, solver_iterations)
        self.reset()

    # -- world lifetime -------------------------------------------------------------------------
    def reset(self) -> None:
        """Empty the world: every rollout starts from a freshly built scene (bit-exact replays)."""
        p.resetSimulation(physicsClientId=self.client)
        p.setAdditionalSearchPath(DATA_PATH, physicsClientId=self.client)
        p.setGravity(0, 0, -9.81, physicsClientId=self.client)
        self.configure(*self.base_settings)
        self.bodies.clear()
        self.step_callbacks.clear()
        self.after_step_callbacks.clear()
        self.step_counts.clear()

    def configure(self, timestep: float, solver_iterations: int) -> None:
        self.timestep = timestep
        self.solver_iterations = solver_iterations
        p.setPhysicsEngineParameter(fixedTimeStep=timestep, numSolverIterations=solver_iterations,
                                    physicsClientId=self.client)

    def close(self) -> None:
        if self.client >= 0:
            with contextlib.suppress(p.error):
                p.disconnect(physicsClientId=self.client)
            self.client = -1

    def __enter__(self) -> Sim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        self.close()

    # -- bodies ---------------------------------------------------------------------------------
    def add(self, name: str, body: int) -> int:
        self.bodies[name] = body
        return body

    def body(self, name: str) -> int:
        return self.bodies[name]

    def load_urdf(self, name: str, path: str, position=(0, 0, 0), orientation=(0, 0, 0, 1), **kwargs) -> int:
        body = p.loadURDF(path, basePosition=position, baseOrientation=orientation,
                          physicsClientId=self.client, **kwargs)
        return self.add(name, body)

    def create_box(self, name: str, half_extents, position, *, mass: float = 0.0, color=None,
                   friction: float | None = None, visual: bool = True, orientation=(0, 0, 0, 1)) -> int:
        """A box body; ``mass=0`` makes it static."""
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half_extents, physicsClientId=self.client)
        vis = -1
        if visual:
            vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half_extents, rgbaColor=color or (0.6, 0.6, 0.6, 1),
                                      physicsClientId=self.client)
        body = p.createMultiBody(mass, col, vis, position, orientation, physicsClientId=self.client)
        if friction is not None:
            p.changeDynamics(body, -1, lateralFriction=friction, physicsClientId=self.client)
        return self.add(name, body)

    def create_cylinder(self, name: str, radius: float, height: float, position, *, mass: float = 0.0,
                        color=None, friction: float | None = None, visual: bool = True) -> int:
        col = p.createCollisionShape(p.GEOM_CYLINDER, radius=radius, height=height, physicsClientId=self.client)
        vis = -1
        if visual:
            vis = p.createVisualShape(p.GEOM_CYLINDER, radius=radius, length=height,
                                      rgbaColor=color or (0.6, 0.6, 0.6, 1), physicsClientId=self.client)
        body = p.createMultiBody(mass, col, vis, position, physicsClientId=self.client)
        if friction is not None:
            p.changeDynamics(body, -1, lateralFriction=friction, physicsClientId=self.client)
        return self.add(name, body)

    # -- queries --------------------------------------------------------------------------------
    def pose(self, name_or_id: str | int) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """Position and quaternion of a body's base link frame (the URDF/link frame)."""
        body = self.bodies[name_or_id] if isinstance(name_or_id, str) else name_or_id
        return p.getBasePositionAndOrientation(body, physicsClientId=self.client)

    def velocity(self, name_or_id: str | int) -> tuple[tuple[float, ...], tuple[float, ...]]:
        body = self.bodies[name_or_id] if isinstance(name_or_id, str) else name_or_id
        return p.getBaseVelocity(body, physicsClientId=self.client)

    def contacts(self, a: str | int, b: str | int, link_a: int | None = None) -> tuple:
        ida = self.bodies[a] if isinstance(a, str) else a
        idb = self.bodies[b] if isinstance(b, str) else b
        kwargs = {} if link_a is None else {"linkIndexA": link_a}
        return p.getContactPoints(ida, idb, physicsClientId=self.client, **kwargs)

    def in_contact(self, a: str | int, b: str | int, link_a: int | None = None) -> bool:
        return len(self.contacts(a, b, link_a)) > 0

    # -- time -----------------------------------------------------------------------------------
    def step(self, count: int = 1) -> None:
        """Advance physics, running ``step_callbacks`` before and ``after_step_callbacks`` after
        each step (their time is counted as ``monitors``, not ``physics``)."""
        start = time.perf_counter()
        monitors = 0.0
        for _ in range(count):
            for callback in self.step_callbacks:
                callback()
            p.stepSimulation(physicsClientId=self.client)
            if self.after_step_callbacks:
                begin = time.perf_counter()
                for callback in self.after_step_callbacks:
                    callback()
                monitors += time.perf_counter() - begin
        self.step_counts[(self.timestep, self.solver_iterations)] += count
        self.timings["physics"] += time.perf_counter() - start - monitors
        if monitors:
            self.timings["monitors"] += monitors

    @property
    def steps(self) -> int:
        """Physics steps since the last reset."""
        return sum(self.step_counts.values())

    def bare_steps(self, counts: dict[tuple[float, int], int]) -> float:
        """Seconds that ``counts`` physics steps take with nothing else: no callbacks, no control,
        no rendering, at each count's own settings (restored afterwards)."""
        saved = (self.timestep, self.solver_iterations)
        start = time.perf_counter()
        for (timestep, iterations), count in counts.items():
            self.configure(timestep, iterations)
            for _ in range(count):
                p.stepSimulation(physicsClientId=self.client)
        seconds = time.perf_counter() - start
        self.configure(*saved)
        return seconds

    @contextlib.contextmanager
    def timed(self, key: str) -> Iterator[None]:
        start = time.perf_counter()
        try:
            yield
        finally:
            self.timings[key] += time.perf_counter() - start
