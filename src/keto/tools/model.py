"""The tool data model: a rigid tool made of convex parts.

A :class:`Tool` is what flows from tool generation into the simulator. Every part is a convex
solid given in the *tool frame*: x runs along the main part (the handle of a labelled tool),
z is up, and the tool rests on the plane z = 0 (every part's lowest vertex touches it), so
dropping it on a table leaves it lying the way it was designed.

Parts carry an optional ``role`` ("handle", "head", "part"). Procedurally generated tools are
labelled, which is what the privileged oracle reads; a user's own mesh or URDF is not.

Mass properties are computed from geometry (uniform density per part, the part's mass
given), not set to a unit tensor as in the authors' code.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

SHAPES = ("box", "cylinder", "capsule", "prism", "mesh")
ROLES = ("handle", "head", "part")

#: facets used to turn round primitives into convex meshes (simulation and export share them)
ROUND_SECTIONS = 24


@dataclass(frozen=True)
class Part:
    """One convex part of a tool.

    Args:
        shape: one of :data:`SHAPES`.
        size: for ``box`` the full extents (x, y, z); for ``cylinder``, ``capsule`` and ``prism``
            (length along local x, diameter across y, diameter across z). A prism is an extruded
            regular polygon with ``sides`` sides, a capsule a cylinder with hemispherical ends
            whose total length is ``size[0]``. Ignored for ``mesh``.
        position: part origin in the tool frame (m).
        quaternion: part orientation in the tool frame, (x, y, z, w) as in PyBullet.
        mass: kg.
        role: "handle", "head", "part" or None for unlabelled (user) parts.
        sides: polygon sides of a prism.
        vertices: (V, 3) vertices of a convex ``mesh`` part, in the part frame.
    """

    shape: str
    size: tuple[float, float, float]
    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float]
    mass: float
    role: str | None = None
    sides: int = 0
    vertices: np.ndarray | None = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        if self.shape not in SHAPES:
            raise ValueError(f"unknown part shape {self.shape!r} (expected one of {', '.join(SHAPES)})")
        if self.role is not None and self.role not in ROLES:
            raise ValueError(f"unknown part role {self.role!r}")
        if not self.mass > 0:
            raise ValueError(f"part mass must be positive, got {self.mass}")
        if self.shape == "mesh":
            if self.vertices is None or np.asarray(self.vertices).ndim != 2 or len(self.vertices) < 4:
                raise ValueError("a mesh part needs at least 4 vertices")
        elif min(self.size) <= 0:
            raise ValueError(f"part size must be positive, got {self.size}")
        if self.shape == "prism" and self.sides < 3:
            raise ValueError("a prism needs at least 3 sides")

    @property
    def transform(self) -> np.ndarray:
        """4x4 pose of the part frame in the tool frame."""
        t = np.eye(4)
        t[:3, :3] = Rotation.from_quat(self.quaternion).as_matrix()
        t[:3, 3] = self.position
        return t

    def local_mesh(self) -> trimesh.Trimesh:
        """The part's convex mesh in its own frame."""
        length, dy, dz = self.size
        if self.shape == "box":
            return trimesh.creation.box(extents=self.size)
        if self.shape == "mesh":
            return trimesh.convex.convex_hull(np.asarray(self.vertices, dtype=float))
        if self.shape == "capsule":
            radius = dy / 2
            mesh = trimesh.creation.capsule(height=max(length - dy, 1e-4), radius=radius,
                                            count=[ROUND_SECTIONS, ROUND_SECTIONS // 2])
            # trimesh builds capsules along z, centred at the origin
            mesh.apply_transform(_z_to_x())
            return mesh
        sections = ROUND_SECTIONS if self.shape == "cylinder" else self.sides
        mesh = trimesh.creation.cylinder(radius=0.5, height=1.0, sections=sections)
        mesh.apply_transform(_z_to_x())
        mesh.apply_scale((length, dy, dz))
        return mesh

    def mesh(self) -> trimesh.Trimesh:
        """The part's convex mesh in the tool frame."""
        mesh = self.local_mesh()
        mesh.apply_transform(self.transform)
        return mesh

    def with_pose(self, position: np.ndarray, quaternion: np.ndarray) -> Part:
        """A copy of this part placed at another pose."""
        return Part(self.shape, self.size, tuple(float(v) for v in position), tuple(float(v) for v in quaternion),
                    self.mass, self.role, self.sides, self.vertices)


def _z_to_x() -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = Rotation.from_euler("y", np.pi / 2).as_matrix()
    return t


@dataclass(frozen=True)
class MassProperties:
    """Mass, centre of mass and inertia tensor (about the COM, tool axes) of a tool."""

    mass: float
    com: np.ndarray
    inertia: np.ndarray

    def principal(self) -> tuple[np.ndarray, np.ndarray]:
        """Principal moments and the quaternion (x, y, z, w) of the principal axes in the tool frame."""
        moments, axes = np.linalg.eigh(self.inertia)
        if np.linalg.det(axes) < 0:
            axes[:, 0] = -axes[:, 0]
        return moments, Rotation.from_matrix(axes).as_quat()


@dataclass(frozen=True)
class Tool:
    """A rigid tool: named convex parts, a family and a surface friction.

    Args:
        name: unique name, e.g. ``test/hammer/0007``.
        family: "hammer", "other" or "user".
        parts: the convex parts (at least one).
        friction: lateral friction coefficient of every part.
        kind: the shape class ("T", "L", "X", "tilted", "three" for generated tools; "mesh" or
            "urdf" for a user's).
        urdf: for a user's URDF loaded as is, its path; the simulator then loads the file.
    """

    name: str
    family: str
    parts: tuple[Part, ...]
    friction: float = 0.8
    kind: str = ""
    urdf: str | None = None

    def __post_init__(self) -> None:
        if not self.parts and self.urdf is None:
            raise ValueError(f"tool {self.name!r} has no parts")

    @property
    def labelled(self) -> bool:
        """True when every part has a role (procedural tools); the oracle needs this."""
        return bool(self.parts) and all(p.role is not None for p in self.parts)

    def parts_with_role(self, role: str) -> list[Part]:
        return [p for p in self.parts if p.role == role]

    @cached_property
    def meshes(self) -> tuple[trimesh.Trimesh, ...]:
        return tuple(p.mesh() for p in self.parts)

    @cached_property
    def mass_properties(self) -> MassProperties:
        """Mass properties from the parts' geometry, each part of uniform density."""
        total = 0.0
        first = np.zeros(3)
        second = np.zeros((3, 3))
        for part, mesh in zip(self.parts, self.meshes, strict=True):
            mesh = mesh.copy()
            mesh.density = part.mass / mesh.volume
            com = mesh.center_mass
            # inertia about the part COM, shifted to the tool origin (parallel axis theorem)
            inertia = mesh.moment_inertia + part.mass * (com @ com * np.eye(3) - np.outer(com, com))
            total += part.mass
            first += part.mass * com
            second += inertia
        com = first / total
        inertia = second - total * (com @ com * np.eye(3) - np.outer(com, com))
        return MassProperties(total, com, 0.5 * (inertia + inertia.T))

    @property
    def mass(self) -> float:
        return float(sum(p.mass for p in self.parts))

    def bounds(self) -> np.ndarray:
        """(2, 3) axis-aligned bounds of the tool in its frame."""
        pts = np.concatenate([m.vertices for m in self.meshes])
        return np.stack([pts.min(0), pts.max(0)])

    def sample_surface(self, count: int, rng: np.random.Generator, role: str | None = None) -> np.ndarray:
        """Points spread over the surface of the parts (optionally of one role), tool frame.

        Sampled per part in proportion to its area; deterministic for a given ``rng`` state.
        """
        chosen = [m for p, m in zip(self.parts, self.meshes, strict=True) if role is None or p.role == role]
        if not chosen:
            raise ValueError(f"tool {self.name!r} has no part with role {role!r}")
        areas = np.array([m.area for m in chosen])
        counts = rng.multinomial(count, areas / areas.sum())
        out = []
        for mesh, n in zip(chosen, counts, strict=True):
            if n == 0:
                continue
            tri = mesh.triangles[rng.choice(len(mesh.faces), size=n, p=mesh.area_faces / mesh.area)]
            u, v = rng.random((2, n))
            flip = u + v > 1
            u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
            out.append(tri[:, 0] + u[:, None] * (tri[:, 1] - tri[:, 0]) + v[:, None] * (tri[:, 2] - tri[:, 0]))
        return np.concatenate(out)
