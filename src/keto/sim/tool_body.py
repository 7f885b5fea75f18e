"""Putting a :class:`~keto.tools.Tool` into the world as one rigid PyBullet body.

Generated tools become one link whose compound collision shape holds one convex shape per part
(boxes as boxes, everything else as the convex hull of the same mesh the exporter writes), so a
tool behaves the same whether it was built here or loaded from its exported URDF. The inertial
frame sits at the geometric centre of mass with the principal axes of the geometric inertia.
"""

from __future__ import annotations

import hashlib
import os

import numpy as np
from scipy.spatial.transform import Rotation

from keto.cache import cache_dir
from keto.sim.pybullet import Sim, p
from keto.tools.model import Part, Tool

ROLE_COLORS = {"handle": (0.72, 0.52, 0.30, 1.0), "head": (0.55, 0.57, 0.62, 1.0), "part": (0.35, 0.45, 0.65, 1.0),
               None: (0.7, 0.5, 0.4, 1.0)}


def part_mesh_file(part: Part) -> str:
    """An OBJ of the part's local convex mesh, written once per distinct part into the cache.

    PyBullet's compound shapes take meshes only from files, and the same file doubles as the
    exported mesh, so a built-in tool and its exported URDF collide identically.
    """
    mesh = part.local_mesh()
    data = mesh.export(file_type="obj").encode()
    path = cache_dir("meshes") / f"{hashlib.sha256(data).hexdigest()[:24]}.obj"
    if not path.exists():
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_bytes(data)
        os.replace(tmp, path)  # atomic, so parallel workers never read half a file
    return str(path)


def _shape_args(tool: Tool) -> dict:
    args: dict[str, list] = {"shapeTypes": [], "halfExtents": [], "fileNames": [], "meshScales": [],
                             "collisionFramePositions": [], "collisionFrameOrientations": []}
    for part in tool.parts:
        if part.shape == "box":
            args["shapeTypes"].append(p.GEOM_BOX)
            args["halfExtents"].append([s / 2 for s in part.size])
            args["fileNames"].append("")
        else:
            args["shapeTypes"].append(p.GEOM_MESH)
            args["halfExtents"].append([0, 0, 0])
            args["fileNames"].append(part_mesh_file(part))
        args["meshScales"].append([1, 1, 1])
        args["collisionFramePositions"].append(list(part.position))
        args["collisionFrameOrientations"].append(list(part.quaternion))
    return args


def spawn_tool(sim: Sim, tool: Tool, position: np.ndarray, yaw: float, *, visual: bool = True) -> int:
    """Create the tool body with its tool frame at ``position`` turned by ``yaw`` about z.

    The tool frame's z = 0 is the plane the tool rests on, so ``position[2]`` is the drop height
    of its lowest point.
    """
    orientation = p.getQuaternionFromEuler([0, 0, yaw])
    if tool.urdf is not None:
        body = p.loadURDF(tool.urdf, basePosition=[0, 0, 0], flags=p.URDF_USE_INERTIA_FROM_FILE,
                          physicsClientId=sim.client)
        lo = np.array(p.getAABB(body, -1, physicsClientId=sim.client)[0])
        for link in range(p.getNumJoints(body, physicsClientId=sim.client)):
            lo = np.minimum(lo, p.getAABB(body, link, physicsClientId=sim.client)[0])
        link_pos, link_orn = tool_frame_pose(sim, body)
        # the tool frame of a user's URDF is its link frame lifted so that its lowest point is at 0
        shift = np.array([0.0, 0.0, link_pos[2] - lo[2]])
        base_pos, base_orn = p.getBasePositionAndOrientation(body, physicsClientId=sim.client)
        offset = np.array(base_pos) - np.array(link_pos)
        world = np.asarray(position) + Rotation.from_quat(orientation).apply(offset + shift)
        p.resetBasePositionAndOrientation(body, world, orientation, physicsClientId=sim.client)
        return sim.add("tool", body)

    mass = tool.mass_properties
    moments, inertial_orn = mass.principal()
    col = p.createCollisionShapeArray(physicsClientId=sim.client, **_shape_args(tool))
    vis = -1
    if visual:
        vis = _visual_shapes(sim, tool)
    # createMultiBody places the base link frame; the inertial frame is given relative to it
    body = p.createMultiBody(baseMass=mass.mass, baseCollisionShapeIndex=col, baseVisualShapeIndex=vis,
                             basePosition=list(position), baseOrientation=orientation,
                             baseInertialFramePosition=mass.com.tolist(),
                             baseInertialFrameOrientation=inertial_orn.tolist(), physicsClientId=sim.client)
    p.changeDynamics(body, -1, localInertiaDiagonal=np.maximum(moments, 1e-7).tolist(),
                     lateralFriction=tool.friction, spinningFriction=0.001, rollingFriction=0.0,
                     physicsClientId=sim.client)
    if visual:
        _colour_parts(sim, body, tool)
    return sim.add("tool", body)


def _visual_shapes(sim: Sim, tool: Tool) -> int:
    args = _shape_args(tool)
    return p.createVisualShapeArray(shapeTypes=args["shapeTypes"], halfExtents=args["halfExtents"],
                                    fileNames=args["fileNames"], meshScales=args["meshScales"],
                                    visualFramePositions=args["collisionFramePositions"],
                                    visualFrameOrientations=args["collisionFrameOrientations"],
                                    physicsClientId=sim.client)


def _colour_parts(sim: Sim, body: int, tool: Tool) -> None:
    for index, part in enumerate(tool.parts):
        p.changeVisualShape(body, -1, shapeIndex=index, rgbaColor=ROLE_COLORS.get(part.role, ROLE_COLORS[None]),
                            physicsClientId=sim.client)


def tool_frame_pose(sim: Sim, body: int) -> tuple[np.ndarray, np.ndarray]:
    """World pose (position, quaternion xyzw) of the tool frame of ``body``.

    PyBullet reports a base's *inertial* frame; undo the local inertial offset to get the link
    (tool) frame that part poses are expressed in.
    """
    pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=sim.client)
    info = p.getDynamicsInfo(body, -1, physicsClientId=sim.client)
    inv_pos, inv_orn = p.invertTransform(info[3], info[4])
    out_pos, out_orn = p.multiplyTransforms(pos, orn, inv_pos, inv_orn)
    return np.array(out_pos), np.array(out_orn)
