"""Export tools to URDF + OBJ folders, and read those folders back exactly.

An exported tool folder is what a user can open in any URDF viewer or load in PyBullet by hand,
and also what keto itself can read back without losing anything: the URDF alone would lose the
part roles (the privileged oracle needs them) and the exact primitive parameters, so every
folder carries a ``manifest.json`` next to the URDF with the full part list. Reading a folder
back rebuilds the tool from the manifest, not from the meshes, so a round trip gives parts equal
to the originals.

Folder layout (``export_tool``)::

    <folder>/<safe tool name>/
        part_00.obj ...   one convex mesh per part, in that PART's frame
        tool.urdf         one link "tool": a visual and a collision per part (the part pose in
                          <origin>), one <inertial> from Tool.mass_properties, <contact> friction
        manifest.json     keto version, tool fields and every part's parameters

The inertial block holds the full inertia tensor about the COM in tool axes. PyBullet only uses
it when the URDF is loaded with ``flags=pybullet.URDF_USE_INERTIA_FROM_FILE`` (it then
diagonalises the tensor itself); without that flag PyBullet recomputes an inertia from the
collision shapes' bounding box.
"""

from __future__ import annotations

import json
import math
import re
import warnings
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from keto import __version__
from keto.errors import KetoError
from keto.tools.model import ROLES, SHAPES, Part, Tool

MANIFEST_NAME = "manifest.json"
URDF_NAME = "tool.urdf"
INDEX_NAME = "index.json"
#: ``format`` of a manifest written by :func:`export_tool`; how other code tells keto's
#: manifest.json apart from any other JSON file that happens to share the name
MANIFEST_FORMAT = "keto-tool"
MANIFEST_VERSION = 1
INDEX_FORMAT = "keto-tool-set"

#: visual colours by part role, so exported tools show their structure in a viewer
_ROLE_RGBA = {"handle": "0.55 0.40 0.25 1", "head": "0.35 0.35 0.40 1", "part": "0.25 0.45 0.60 1",
              None: "0.70 0.70 0.70 1"}


def safe_name(name: str) -> str:
    """A file-system friendly folder name for a tool name (``test/hammer/0007`` -> ``test_hammer_0007``).

    Tool names contain slashes (split/family/index); anything other than letters, digits, dot,
    dash and underscore becomes an underscore so the name is one path component on any OS.
    """
    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._")
    return safe or "tool"


def _num(value: float) -> str:
    """Shortest text that reads back as exactly the same float (URDF and OBJ share it)."""
    return repr(float(value))


def write_obj(mesh: trimesh.Trimesh, path: Path) -> None:
    """Write a triangle mesh as a plain OBJ (vertices and faces only).

    Written by hand rather than with ``mesh.export`` so the file is byte-for-byte deterministic
    (no header with a library version, no normals or material files) and floats are exact.
    """
    lines = [f"v {_num(x)} {_num(y)} {_num(z)}" for x, y, z in np.asarray(mesh.vertices, dtype=float)]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in np.asarray(mesh.faces, dtype=int)]
    Path(path).write_text("\n".join(lines) + "\n", encoding="ascii")


def _rpy(quaternion: Sequence[float]) -> np.ndarray:
    """URDF roll-pitch-yaw (fixed axes x, y, z) of a quaternion (x, y, z, w)."""
    with warnings.catch_warnings():
        # at pitch = +-90 deg scipy warns about gimbal lock but still returns an equivalent rotation
        warnings.simplefilter("ignore", UserWarning)
        return Rotation.from_quat(quaternion).as_euler("xyz")


def _origin(parent: ET.Element, xyz: Sequence[float], rpy: Sequence[float]) -> None:
    ET.SubElement(parent, "origin", xyz=" ".join(_num(v) for v in xyz), rpy=" ".join(_num(v) for v in rpy))


def tool_urdf(tool: Tool, mesh_files: Sequence[str]) -> str:
    """The URDF text of a tool whose part ``i`` mesh (in the part frame) is ``mesh_files[i]``."""
    robot = ET.Element("robot", name=safe_name(tool.name))
    link = ET.SubElement(robot, "link", name="tool")
    contact = ET.SubElement(link, "contact")
    ET.SubElement(contact, "lateral_friction", value=_num(tool.friction))

    props = tool.mass_properties
    inertial = ET.SubElement(link, "inertial")
    _origin(inertial, props.com, (0.0, 0.0, 0.0))
    ET.SubElement(inertial, "mass", value=_num(props.mass))
    i = props.inertia
    ET.SubElement(inertial, "inertia", ixx=_num(i[0, 0]), ixy=_num(i[0, 1]), ixz=_num(i[0, 2]),
                  iyy=_num(i[1, 1]), iyz=_num(i[1, 2]), izz=_num(i[2, 2]))

    for index, (part, mesh_file) in enumerate(zip(tool.parts, mesh_files, strict=True)):
        rpy = _rpy(part.quaternion)
        visual = ET.SubElement(link, "visual", name=f"part_{index:02d}")
        _origin(visual, part.position, rpy)
        ET.SubElement(ET.SubElement(visual, "geometry"), "mesh", filename=mesh_file, scale="1 1 1")
        material = ET.SubElement(visual, "material", name=part.role or "user")
        ET.SubElement(material, "color", rgba=_ROLE_RGBA[part.role])
        collision = ET.SubElement(link, "collision", name=f"part_{index:02d}")
        _origin(collision, part.position, rpy)
        ET.SubElement(ET.SubElement(collision, "geometry"), "mesh", filename=mesh_file, scale="1 1 1")

    ET.indent(robot, space="  ")
    return '<?xml version="1.0"?>\n' + ET.tostring(robot, encoding="unicode") + "\n"


def _part_record(part: Part, mesh_file: str) -> dict[str, Any]:
    record: dict[str, Any] = {
        "shape": part.shape,
        "size": [float(v) for v in part.size],
        "position": [float(v) for v in part.position],
        "quaternion": [float(v) for v in part.quaternion],
        "mass": float(part.mass),
        "role": part.role,
        "sides": int(part.sides),
        "mesh": mesh_file,
    }
    if part.shape == "mesh":
        record["vertices"] = np.asarray(part.vertices, dtype=float).tolist()
    return record


def _json_text(data: dict[str, Any], list_key: str) -> str:
    """JSON with one line per top-level key and one line per entry of ``data[list_key]``.

    Readable and diff-friendly, where ``indent=1`` would put every coordinate on its own line.
    """
    lines = []
    for key, value in data.items():
        if key == list_key:
            entries = ",\n".join("  " + json.dumps(v) for v in value)
            lines.append(f" {json.dumps(key)}: [\n{entries}\n ]")
        else:
            lines.append(f" {json.dumps(key)}: {json.dumps(value)}")
    return "{\n" + ",\n".join(lines) + "\n}\n"


def export_tool(tool: Tool, folder: Path) -> Path:
    """Write ``tool`` to ``folder/<safe tool name>/`` (OBJs, ``tool.urdf``, ``manifest.json``).

    Returns the tool folder. Re-exporting into an existing folder replaces the files and removes
    part meshes left over from an earlier export with more parts.
    """
    if not tool.parts:
        raise KetoError(f"tool {tool.name!r} has no parts to export (it is a URDF already: {tool.urdf})")
    target = Path(folder) / safe_name(tool.name)
    target.mkdir(parents=True, exist_ok=True)

    mesh_files = [f"part_{i:02d}.obj" for i in range(len(tool.parts))]
    for stale in target.glob("part_*.obj"):
        if stale.name not in mesh_files:
            stale.unlink()
    for part, mesh_file in zip(tool.parts, mesh_files, strict=True):
        write_obj(part.local_mesh(), target / mesh_file)

    (target / URDF_NAME).write_text(tool_urdf(tool, mesh_files), encoding="utf-8")
    manifest = {
        "format": MANIFEST_FORMAT,
        "format_version": MANIFEST_VERSION,
        "keto_version": __version__,
        "name": tool.name,
        "family": tool.family,
        "kind": tool.kind,
        "friction": float(tool.friction),
        "urdf": URDF_NAME,
        "mass": float(tool.mass),
        "parts": [_part_record(p, f) for p, f in zip(tool.parts, mesh_files, strict=True)],
    }
    (target / MANIFEST_NAME).write_text(_json_text(manifest, "parts"), encoding="utf-8")
    return target


def read_manifest(path: Path) -> dict[str, Any] | None:
    """The parsed ``manifest.json`` at ``path`` if it is one written by :func:`export_tool`, else None.

    Used to decide whether a folder is an exported keto tool; a file that is missing, not JSON
    or written by something else gives None rather than an error.
    """
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if isinstance(data, dict) and data.get("format") == MANIFEST_FORMAT:
        return data
    return None


def is_exported(folder: Path) -> bool:
    """True when ``folder`` holds a ``manifest.json`` written by :func:`export_tool`."""
    return read_manifest(Path(folder) / MANIFEST_NAME) is not None


class _Bad(Exception):
    """A manifest problem; turned into a one-line KetoError naming the file."""


def _get(record: dict[str, Any], key: str, where: str) -> Any:
    if key not in record:
        raise _Bad(f"{where}missing {key!r}")
    return record[key]


def _floats(value: Any, count: int, what: str) -> tuple[float, ...]:
    if (not isinstance(value, list) or len(value) != count
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
        raise _Bad(f"{what} must be a list of {count} numbers")
    out = tuple(float(v) for v in value)
    if not all(math.isfinite(v) for v in out):
        raise _Bad(f"{what} must be finite")
    return out


def _string(value: Any, what: str) -> str:
    if not isinstance(value, str):
        raise _Bad(f"{what} must be a string")
    return value


def _number(value: Any, what: str) -> float:
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
        raise _Bad(f"{what} must be a finite number")
    return float(value)


def _part_from_record(record: Any, index: int) -> Part:
    where = f"part {index}: "
    if not isinstance(record, dict):
        raise _Bad(f"{where}must be an object")
    shape = _string(_get(record, "shape", where), where + "shape")
    if shape not in SHAPES:
        raise _Bad(f"{where}unknown shape {shape!r} (expected one of {', '.join(SHAPES)})")
    size = _floats(_get(record, "size", where), 3, where + "size")
    position = _floats(_get(record, "position", where), 3, where + "position")
    quaternion = _floats(_get(record, "quaternion", where), 4, where + "quaternion")
    if abs(math.sqrt(sum(q * q for q in quaternion)) - 1.0) > 1e-6:
        raise _Bad(f"{where}quaternion must have unit length")
    mass = _number(_get(record, "mass", where), where + "mass")
    role = _get(record, "role", where)
    if role is not None and role not in ROLES:
        raise _Bad(f"{where}unknown role {role!r} (expected one of {', '.join(ROLES)} or null)")
    sides = _get(record, "sides", where)
    if not isinstance(sides, int) or isinstance(sides, bool):
        raise _Bad(f"{where}sides must be an integer")
    _string(_get(record, "mesh", where), where + "mesh")
    vertices = None
    if shape == "mesh":
        raw = _get(record, "vertices", where)
        try:
            vertices = np.array(raw, dtype=float)
        except (TypeError, ValueError):
            raise _Bad(f"{where}vertices must be a list of [x, y, z] numbers") from None
        if vertices.ndim != 2 or vertices.shape[1] != 3 or not np.isfinite(vertices).all():
            raise _Bad(f"{where}vertices must be a list of finite [x, y, z] numbers")
    try:
        return Part(shape, size, position, quaternion, mass, role, sides, vertices)
    except ValueError as err:
        raise _Bad(f"{where}{err}") from None


def load_exported(folder: Path) -> Tool:
    """Rebuild the exact tool from a folder written by :func:`export_tool`.

    ``folder`` may also be the ``manifest.json`` itself. Parts come from the manifest (roles
    included, so the oracle can use them), not from the meshes. A malformed manifest raises a
    :class:`KetoError` naming the file and the problem.
    """
    folder = Path(folder)
    path = folder if folder.name == MANIFEST_NAME and folder.is_file() else folder / MANIFEST_NAME
    if not path.is_file():
        raise KetoError(f"{path}: no such file (an exported tool folder needs a {MANIFEST_NAME})")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise KetoError(f"{path}: cannot read ({err.__class__.__name__})") from None
    try:
        data = json.loads(text)
    except ValueError as err:
        raise KetoError(f"{path}: not valid JSON ({err})") from None
    try:
        if not isinstance(data, dict):
            raise _Bad("must be a JSON object")
        fmt = data.get("format")
        if fmt != MANIFEST_FORMAT:
            raise _Bad(f"format is {fmt!r}, expected {MANIFEST_FORMAT!r} (not written by keto's export_tool)")
        version = data.get("format_version")
        if version != MANIFEST_VERSION:
            raise _Bad(f"format_version {version!r} is not supported (this keto reads {MANIFEST_VERSION})")
        name = _string(_get(data, "name", ""), "name")
        family = _string(_get(data, "family", ""), "family")
        kind = _string(_get(data, "kind", ""), "kind")
        friction = _number(_get(data, "friction", ""), "friction")
        if friction < 0:
            raise _Bad("friction must not be negative")
        records = _get(data, "parts", "")
        if not isinstance(records, list) or not records:
            raise _Bad("parts must be a non-empty list")
        parts = tuple(_part_from_record(r, i) for i, r in enumerate(records))
    except _Bad as err:
        raise KetoError(f"{path}: {err}") from None
    return Tool(name=name, family=family, parts=parts, friction=friction, kind=kind)


def export_set(tools: Iterable[Tool], out: Path, progress: bool = True) -> list[Path]:
    """Export every tool into ``out`` and write ``out/index.json`` listing names and folders.

    Shows a tqdm progress bar when ``progress``. Two tools whose folder names would collide are
    refused before anything is written, since one would silently overwrite the other.
    """
    from tqdm import tqdm

    tools = list(tools)
    seen: dict[str, str] = {}
    for tool in tools:
        folder = safe_name(tool.name)
        if folder in seen:
            raise KetoError(f"tools {seen[folder]!r} and {tool.name!r} would both be exported to {folder!r}")
        seen[folder] = tool.name
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    folders = [export_tool(t, out) for t in tqdm(tools, desc="exporting tools", unit="tool", disable=not progress)]
    index = {
        "format": INDEX_FORMAT,
        "keto_version": __version__,
        "tools": [{"name": t.name, "folder": f.name} for t, f in zip(tools, folders, strict=True)],
    }
    (out / INDEX_NAME).write_text(_json_text(index, "tools"), encoding="utf-8")
    return folders
