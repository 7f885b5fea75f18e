"""A user's own tool: a URDF file or a mesh (OBJ/STL).

A URDF is checked (parseable, has a link, every mesh it names exists) and then handed to the
simulator as is, unless it is a keto export, in which case the labelled parts are read back.

A mesh becomes convex parts, because the simulator builds tools from convex parts (PyBullet
collides a mesh as its convex hull, so a concave hammer would turn into a solid blob). A convex
mesh is one part; anything else is decomposed with PyBullet's V-HACD. Decomposition takes
seconds, so its result is cached under ``$KETO_CACHE_DIR/vhacd`` (default ``~/.cache/keto/vhacd``),
keyed by the SHA-256 of the mesh file's bytes. The tool is then moved into the tool frame
convention of :mod:`keto.tools.model`: lowest point on z = 0, bounding box centred in x and y.
User tools are unlabelled (no part roles), so the privileged oracle cannot use them.
"""

from __future__ import annotations

import ctypes
import hashlib
import math
import os
import sys
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TypeVar

import numpy as np
import trimesh

from keto.cache import cache_dir
from keto.errors import KetoError
from keto.tools.export import MANIFEST_NAME, load_exported, read_manifest, write_obj
from keto.tools.model import Part, Tool

#: a tool's largest extent must lie in this range (m); anything else is almost surely in other units
MIN_EXTENT = 0.02
MAX_EXTENT = 1.0
#: a mesh counts as convex when its volume is within this fraction of its convex hull's
CONVEX_TOLERANCE = 0.02
MESH_SUFFIXES = (".obj", ".stl")
#: pieces of a decomposition smaller than this (m^3) are V-HACD slivers, dropped
_MIN_PIECE_VOLUME = 1e-10

T = TypeVar("T")


# --------------------------------------------------------------------------------------------- URDF

def _first_line(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return text[0] if text else err.__class__.__name__


def _parse_urdf(path: Path) -> ET.Element:
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as err:
        raise KetoError(f"{path}: not a parseable URDF ({_first_line(err)})") from None
    except OSError as err:
        raise KetoError(f"{path}: cannot read ({err.strerror or err.__class__.__name__})") from None
    if root.tag != "robot":
        raise KetoError(f"{path}: not a URDF (root element is <{root.tag}>, expected <robot>)")
    if root.find("link") is None:
        raise KetoError(f"{path}: the URDF has no <link>")
    return root


def _resolve_mesh(path: Path, ref: str) -> Path:
    if ref.startswith("package://"):
        raise KetoError(f"{path}: mesh {ref!r} uses package://, which keto cannot resolve; "
                        "give mesh paths relative to the URDF's folder")
    if ref.startswith("file://"):
        ref = ref[len("file://"):]
    elif "://" in ref:
        raise KetoError(f"{path}: mesh {ref!r} is a URL; give mesh paths relative to the URDF's folder")
    mesh = Path(ref)
    return mesh if mesh.is_absolute() else path.parent / mesh


def urdf_mesh_files(path: Path) -> list[Path]:
    """The mesh files a URDF names, resolved against its folder; checked to exist.

    Raises a KetoError for an unparseable URDF, one without links, a ``package://`` or URL
    reference, a ``<mesh>`` without a filename, or a mesh file that does not exist.
    """
    path = Path(path)
    root = _parse_urdf(path)
    files = []
    for element in root.iter("mesh"):
        ref = element.get("filename")
        if not ref:
            raise KetoError(f"{path}: a <mesh> element has no filename")
        mesh = _resolve_mesh(path, ref)
        if not mesh.is_file():
            raise KetoError(f"{path}: mesh {ref!r} not found (looked for {mesh})")
        files.append(mesh)
    return files


def load_urdf(path: Path) -> Tool:
    """A user's URDF as a tool the simulator loads as is (``kind="urdf"``, no parts).

    If the URDF sits in a folder written by :func:`keto.tools.export.export_tool`, the labelled
    tool is read back from its manifest instead, so an exported tool keeps its part roles.
    The tool's ``urdf`` is the absolute path, so it stays valid whatever the working directory.
    """
    path = Path(path)
    if not path.is_file():
        raise KetoError(f"{path}: no such file")
    manifest = read_manifest(path.parent / MANIFEST_NAME)
    if manifest is not None and manifest.get("urdf") == path.name:
        return load_exported(path.parent)
    urdf_mesh_files(path)
    return Tool(name=path.stem, family="user", parts=(), kind="urdf", urdf=str(path.resolve()))


# --------------------------------------------------------------------------------------------- meshes

@contextmanager
def _stdout_silenced() -> Iterator[None]:
    """Send file descriptor 1 to /dev/null: V-HACD prints progress from C, past sys.stdout."""
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        try:
            yield
        finally:
            try:  # flush C stdio buffers while they still point at /dev/null
                ctypes.CDLL(None).fflush(None)
            except Exception:  # no C library to flush through (e.g. Windows): nothing buffered to lose
                pass
            os.dup2(saved, 1)
    finally:
        os.close(devnull)
        os.close(saved)


def _silenced(fn: Callable[[], T]) -> T:
    with _stdout_silenced():
        return fn()


def read_obj_objects(path: Path) -> list[np.ndarray]:
    """The vertices of each ``o`` object of an OBJ file (what V-HACD writes: one object per hull).

    Each object's vertices are those its faces reference, so it works whether the file lists
    every object's vertices before its faces or all vertices first. trimesh can also split on
    objects (``split_objects=True``), but returns them keyed by name in no fixed order; this
    keeps the file order, which makes part order deterministic.
    """
    vertices: list[list[float]] = []
    objects: list[list[int]] = []
    current: list[int] | None = None
    for line in Path(path).read_text(encoding="utf-8", errors="replace").splitlines():
        tokens = line.split()
        if not tokens:
            continue
        if tokens[0] == "v" and len(tokens) >= 4:
            vertices.append([float(t) for t in tokens[1:4]])
        elif tokens[0] in ("o", "g"):
            current = []
            objects.append(current)
        elif tokens[0] == "f":
            if current is None:
                current = []
                objects.append(current)
            for token in tokens[1:]:
                index = int(token.split("/")[0])
                current.append(index - 1 if index > 0 else len(vertices) + index)
    table = np.array(vertices, dtype=float).reshape(-1, 3)
    return [table[sorted(set(indices))] for indices in objects if indices]


def _spans_volume(points: np.ndarray) -> bool:
    """True when the points are not (nearly) flat, so a convex hull with volume exists.

    Checked up front because qhull fails on flat input and trimesh's fallback needs networkx.
    """
    if len(points) < 4:
        return False
    centred = points - points.mean(0)
    singular = np.linalg.svd(centred, compute_uv=False)
    return bool(singular[-1] > 1e-6 * max(singular[0], 1e-12))


def _hull(points: np.ndarray) -> trimesh.Trimesh | None:
    if not _spans_volume(points):
        return None
    try:
        hull = trimesh.convex.convex_hull(points)
    except Exception:  # qhull errors on degenerate pieces
        return None
    return hull if hull.volume > _MIN_PIECE_VOLUME else None


def _vhacd(mesh: trimesh.Trimesh, digest: str, path: Path) -> list[np.ndarray]:
    """Convex pieces (vertex arrays) of a mesh, from the cache or from a fresh V-HACD run."""
    cache = cache_dir("vhacd") / f"{digest}.obj"
    if cache.is_file():
        try:
            pieces = read_obj_objects(cache)
            if pieces:
                return pieces
        except (OSError, ValueError):
            pass  # a damaged cache entry: decompose again and overwrite it
    from keto.sim.pybullet import p as pybullet  # imported here: the simulator is only needed for V-HACD

    with tempfile.TemporaryDirectory(prefix="keto-vhacd-") as tmp:
        source, result, log = Path(tmp, "in.obj"), Path(tmp, "out.obj"), Path(tmp, "log.txt")
        write_obj(mesh, source)
        _silenced(lambda: pybullet.vhacd(str(source), str(result), str(log)))
        if not result.is_file():
            raise KetoError(f"{path}: convex decomposition (V-HACD) wrote no output")
        pieces = read_obj_objects(result)
        try:
            cache.parent.mkdir(parents=True, exist_ok=True)
            partial = cache.with_suffix(f".{os.getpid()}.tmp")
            partial.write_bytes(result.read_bytes())
            os.replace(partial, cache)  # atomic, so a concurrent reader never sees half a file
        except OSError:
            pass  # an unwritable cache only costs time
    return pieces


def _read_mesh(path: Path) -> trimesh.Trimesh:
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except (ImportError, UnicodeDecodeError):
        # trimesh reaches for an optional text-encoding detector on bytes it cannot decode
        raise KetoError(f"{path}: not a readable {path.suffix.lstrip('.').upper()} mesh (undecodable bytes)") from None
    except Exception as err:
        raise KetoError(f"{path}: cannot read the mesh ({_first_line(err)})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.vertices) == 0 or len(mesh.faces) == 0:
        raise KetoError(f"{path}: the mesh is empty or unreadable (no triangles)")
    if not np.isfinite(mesh.vertices).all():
        raise KetoError(f"{path}: the mesh has non-finite vertex coordinates")
    mesh.merge_vertices()
    return mesh


def load_mesh(path: Path, *, mass: float = 0.3) -> Tool:
    """A user's OBJ or STL mesh as an unlabelled tool of convex ``mesh`` parts.

    Args:
        path: the mesh file, in metres (largest extent 0.02-1.0 m).
        mass: total mass in kg, shared among the parts by volume (uniform density).

    A convex mesh (volume within 2 % of its hull's) is one part; otherwise V-HACD splits it into
    convex pieces (cached). The tool is re-posed so that its lowest point is on z = 0 and its
    x-y bounding box is centred on the origin.
    """
    path = Path(path)
    if not path.is_file():
        raise KetoError(f"{path}: no such file")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise KetoError(f"{path}: unsupported mesh format {path.suffix!r} (expected .obj or .stl)")
    if not (isinstance(mass, (int, float)) and math.isfinite(mass) and mass > 0):
        raise KetoError(f"{path}: mass must be a positive number of kg, got {mass!r}")
    data = path.read_bytes()
    mesh = _read_mesh(path)
    extent = float(mesh.extents.max())
    if not MIN_EXTENT <= extent <= MAX_EXTENT:
        raise KetoError(f"{path}: largest extent {extent:g} is outside {MIN_EXTENT:g}-{MAX_EXTENT:g} m; "
                        "expected metres (scale a mesh in millimetres by 0.001)")
    hull = _hull(np.asarray(mesh.vertices, dtype=float))
    if hull is None:
        raise KetoError(f"{path}: the mesh is flat (it encloses no volume)")

    convex = (mesh.is_watertight and mesh.is_winding_consistent
              and abs(abs(mesh.volume) - hull.volume) <= CONVEX_TOLERANCE * hull.volume)
    if convex:
        hulls = [hull]
    else:
        pieces = _vhacd(mesh, hashlib.sha256(data).hexdigest(), path)
        hulls = [h for h in (_hull(p) for p in pieces) if h is not None]
        if not hulls:
            raise KetoError(f"{path}: convex decomposition (V-HACD) gave no usable pieces")

    points = np.concatenate([h.vertices for h in hulls])
    low, high = points.min(0), points.max(0)
    shift = np.array([-(low[0] + high[0]) / 2, -(low[1] + high[1]) / 2, -low[2]])
    volumes = np.array([h.volume for h in hulls])
    parts = []
    for h, volume in zip(hulls, volumes, strict=True):
        vertices = np.asarray(h.vertices, dtype=float) + shift
        size = tuple(float(v) for v in vertices.max(0) - vertices.min(0))
        parts.append(Part(shape="mesh", size=size, position=(0.0, 0.0, 0.0), quaternion=(0.0, 0.0, 0.0, 1.0),
                          mass=float(mass * volume / volumes.sum()), role=None, vertices=vertices))
    return Tool(name=path.stem, family="user", parts=tuple(parts), kind="mesh")
