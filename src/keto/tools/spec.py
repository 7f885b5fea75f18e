"""Tool specs: the one string a user gives to say which tools to use.

A spec is one of

* a built-in set name, ``test/hammer``, optionally with a count of tools from its start,
  ``test/hammer:50``;
* a single ``.urdf``, ``.obj`` or ``.stl`` file (or an exported tool's ``manifest.json``);
* a folder. An exported tool folder (with keto's ``manifest.json``) is that one tool. Otherwise
  every ``.urdf``, ``.obj`` and ``.stl`` file in it is a tool, except meshes that a URDF in the
  folder refers to (those belong to the URDF), and every subfolder that holds one tool (an
  exported tool folder, or a ``.urdf`` with the meshes it names) adds that tool. Anything else
  (READMEs, unrelated JSON, an export's ``index.json``) is ignored.

Tools are sorted by name, so a spec always gives the same tools in the same order. Problems
raise :class:`KetoError` with a one-line message, for the CLI to print.
"""

from __future__ import annotations

import dataclasses
import itertools
import os
import xml.etree.ElementTree as ET
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from keto.errors import KetoError
from keto.tools.export import MANIFEST_NAME, is_exported, load_exported
from keto.tools.generator import BUILTIN_SETS, SPLIT_SIZES, SPLITS, builtin_set
from keto.tools.loading import MESH_SUFFIXES, load_mesh, load_urdf, urdf_mesh_files
from keto.tools.model import Tool

TOOL_SUFFIXES = (".urdf",) + MESH_SUFFIXES
_SETS = ", ".join(BUILTIN_SETS)


def _builtin(spec: str) -> tuple[Tool, ...] | None:
    """The tools of a built-in set spec (``name`` or ``name:count``), or None if it is not one."""
    name, sep, count_text = spec.partition(":")
    if name not in BUILTIN_SETS:
        return None
    size = SPLIT_SIZES[name.split("/")[0]]
    count = size
    if sep:
        try:
            count = int(count_text)
        except ValueError:
            raise KetoError(f"bad tool count {count_text!r} in {spec!r} (expected a whole number 1-{size})") from None
        if not 1 <= count <= size:
            raise KetoError(f"bad tool count {count} in {spec!r}: {name} has {size} tools (use 1-{size})")
    return builtin_set(name, count)


def _looks_like_set(spec: str) -> bool:
    """Whether a spec that is not an existing path was probably meant as a built-in set name."""
    name, sep, count = spec.partition(":")
    pieces = name.split("/")
    return bool(sep and count.isdigit()) or (len(pieces) == 2 and pieces[0] in SPLITS)


def _visible(path: Path) -> bool:
    return not path.name.startswith(".")


def _load_file(path: Path) -> Tool:
    suffix = path.suffix.lower()
    if suffix == ".urdf":
        return load_urdf(path)
    if suffix in MESH_SUFFIXES:
        return load_mesh(path)
    if path.name == MANIFEST_NAME:
        return load_exported(path.parent)
    raise KetoError(f"{path}: not a tool file (expected .urdf, .obj or .stl)")


def _files(folder: Path, suffixes: tuple[str, ...]) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and _visible(p) and p.suffix.lower() in suffixes)


def _subfolder_tools(folder: Path, referenced: set[Path]) -> list[Tool]:
    """Tools held by subfolders: exported tool folders, or folders with their own URDF."""
    tools = []
    for sub in sorted(p for p in folder.iterdir() if p.is_dir() and _visible(p)):
        if is_exported(sub):
            tools.append(load_exported(sub))
            continue
        urdfs = _files(sub, (".urdf",))
        for urdf in urdfs:
            referenced.update(m.resolve() for m in urdf_mesh_files(urdf))
            tool = load_urdf(urdf)
            if tool.kind == "urdf":
                # name it after its folder (robot/model.urdf is common), or folder/stem if several
                name = sub.name if len(urdfs) == 1 else f"{sub.name}/{urdf.stem}"
                tool = dataclasses.replace(tool, name=name)
            tools.append(tool)
    return tools


def _folder_tools(folder: Path) -> list[Tool]:
    if is_exported(folder):
        return [load_exported(folder)]
    referenced: set[Path] = set()
    tools = []
    for urdf in _files(folder, (".urdf",)):
        referenced.update(m.resolve() for m in urdf_mesh_files(urdf))
        tools.append(load_urdf(urdf))
    tools += _subfolder_tools(folder, referenced)
    tools += [load_mesh(m) for m in _files(folder, MESH_SUFFIXES) if m.resolve() not in referenced]
    return tools


def resolve_tools(spec: str | os.PathLike[str]) -> tuple[Tool, ...]:
    """The tools a spec names (see the module docstring), sorted by name.

    Raises KetoError for an unknown built-in set, a bad count, a path that does not exist, a
    folder without tools, two tools with the same name, or any problem loading a tool.
    """
    text = os.fspath(spec).strip()
    if not text:
        raise KetoError(f"empty tool spec (give a built-in set such as {BUILTIN_SETS[-2]}, a file or a folder)")
    tools = _builtin(text)
    if tools is not None:
        return tools
    path = Path(text).expanduser()
    if not path.exists():
        if _looks_like_set(text):
            raise KetoError(f"unknown built-in tool set {text.partition(':')[0]!r} (built-in sets: {_SETS})")
        raise KetoError(f"no such file or folder: {text!r} (nor a built-in tool set: {_SETS})")
    if path.is_file():
        return (_load_file(path),)
    try:
        found = _folder_tools(path)
    except PermissionError as err:
        raise KetoError(f"{err.filename or path}: permission denied") from None
    if not found:
        raise KetoError(f"{path}: no tools found (expected .urdf, .obj or .stl files, "
                        "or subfolders holding one tool each)")
    found.sort(key=lambda t: t.name)
    for a, b in itertools.pairwise(found):
        if a.name == b.name:
            raise KetoError(f"{path}: two tools are named {a.name!r}; rename one of the files")
    return tuple(found)


# --------------------------------------------------------------------------------------------- table

def _origin_matrix(element: ET.Element | None) -> np.ndarray:
    t = np.eye(4)
    if element is not None:
        t[:3, 3] = [float(v) for v in element.get("xyz", "0 0 0").split()]
        t[:3, :3] = Rotation.from_euler("xyz", [float(v) for v in element.get("rpy", "0 0 0").split()]).as_matrix()
    return t


def _geometry_points(geometry: ET.Element, folder: Path) -> np.ndarray | None:
    shape = next(iter(geometry), None)
    if shape is None:
        return None
    if shape.tag == "box":
        return trimesh.creation.box(extents=[float(v) for v in shape.get("size", "").split()]).vertices
    if shape.tag == "cylinder":
        return trimesh.creation.cylinder(radius=float(shape.get("radius")), height=float(shape.get("length"))).vertices
    if shape.tag == "sphere":
        return trimesh.creation.icosphere(subdivisions=1, radius=float(shape.get("radius"))).vertices
    if shape.tag == "mesh":
        ref = shape.get("filename", "")
        mesh = trimesh.load(folder / ref.removeprefix("file://"), force="mesh", process=False)
        scale = [float(v) for v in shape.get("scale", "1 1 1").split()]
        return np.asarray(mesh.vertices) * scale
    return None


def urdf_summary(path: Path) -> tuple[float | None, float | None]:
    """(total mass, longest bounding-box side) of a URDF, each None when it cannot be told.

    The length is only computed for a single-link URDF (no joints to pose); the mass is the sum
    of the links' inertial masses. For display only: any problem gives None, never an error.
    """
    try:
        root = ET.parse(path).getroot()
        masses = [float(m.get("value")) for m in root.iter("mass")]
        mass = sum(masses) if masses else None
    except Exception:
        return None, None
    try:
        links = root.findall("link")
        if len(links) != 1:
            return mass, None
        points = []
        for collision in links[0].iter("collision"):
            geometry = collision.find("geometry")
            local = None if geometry is None else _geometry_points(geometry, Path(path).parent)
            if local is not None and len(local):
                t = _origin_matrix(collision.find("origin"))
                points.append(np.asarray(local) @ t[:3, :3].T + t[:3, 3])
        if not points:
            return mass, None
        pts = np.concatenate(points)
        return mass, float((pts.max(0) - pts.min(0)).max())
    except Exception:
        return mass, None


def describe_tools(tools: Iterable[Tool]) -> str:
    """A plain-text table of tools (for ``keto tools show SPEC``).

    Columns: name, family, kind, parts, mass (kg), length (m, the longest bounding-box side) and
    whether the tool is labelled (has part roles, so the oracle can use it). A URDF tool has no
    keto parts; its mass and length are read from the file where possible, else shown as "-".
    """
    header = ("name", "family", "kind", "parts", "mass kg", "length m", "labelled")
    rows = []
    for tool in tools:
        if tool.parts:
            bounds = tool.bounds()
            mass, length, parts = tool.mass, float((bounds[1] - bounds[0]).max()), str(len(tool.parts))
        else:
            mass, length = urdf_summary(Path(tool.urdf)) if tool.urdf else (None, None)
            parts = "-"
        rows.append((tool.name, tool.family, tool.kind or "-", parts,
                     "-" if mass is None else f"{mass:.3f}", "-" if length is None else f"{length:.3f}",
                     "yes" if tool.labelled else "no"))
    right = {3, 4, 5}
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]

    def line(row: tuple[str, ...]) -> str:
        cells = [c.rjust(w) if i in right else c.ljust(w) for i, (c, w) in enumerate(zip(row, widths, strict=True))]
        return "  ".join(cells).rstrip()

    out = [line(header), line(tuple("-" * w for w in widths)), *(line(r) for r in rows)]
    out.append(f"{len(rows)} tool{'s' if len(rows) != 1 else ''}")
    return "\n".join(out)
