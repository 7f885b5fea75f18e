"""From a real capture to a tool cloud in the table frame the keypoint models were trained in.

The simulated observation (:mod:`keto.sim.camera`) is the tool alone, 1024 points in the world
frame, whose table top is the plane z = 0 with z up. A real capture holds a table, a floor, edge
spikes and a sensor frame of its own, so this module turns it into the same thing:

1. read a point cloud (``.ply``, ``.pcd``, ``.npy``) or back-project a depth image (``.npy``,
   16-bit ``.png``) with pinhole intrinsics; invalid pixels (NaN, inf, 0, beyond the sensor's
   range) are dropped, not errors;
2. fit the table plane with RANSAC (vectorised numpy, seeded by an explicit Generator), then
   refine it by least squares on its inliers;
3. keep what stands ``min_height`` above the plane over the table's footprint, drop edge spikes
   (statistical outlier removal), cluster the rest (pieces connected by 1 cm hops, pieces within
   3 cm grouped: depth loses parts of tools) and take the largest group that lies surrounded by
   table and off the image border: the tool. With a colour image, tool-coloured pixels attached
   to it (thin, dark or shiny parts the depth missed) are added;
4. express everything in a table frame: the plane is z = 0, z points to the camera, and the tool's
   centroid sits where the simulator spawns tools (:data:`keto.env.SPAWN_CENTRE`).

Only the heights above the table and the metric scale matter to the networks: the canonical frame
(:mod:`keto.models.frame`) removes the planar translation and rotation of every cloud, so the
choice of x axis and origin in step 4 is cosmetic (it makes the numbers read like the simulator's).
Nothing here rescales a tool: a real tool larger than the simulated ones stays larger.

Every function is pure (no I/O except the readers and writers); every problem with a user's file is
a one-line :class:`~keto.errors.KetoError`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from keto.errors import KetoError

CLOUD_SUFFIXES = (".ply", ".pcd", ".npy")
DEPTH_SUFFIXES = (".npy", ".png")
RGB_SUFFIXES = (".npy", ".png", ".jpg", ".jpeg")
#: depth beyond this (m) is no valid reading for any tabletop RGB-D sensor (Kinect v2: 0.5-4.5 m)
MAX_RANGE = 8.0
#: where the simulator spawns tools (world x, y; :data:`keto.env.SPAWN_CENTRE`, not imported: that pulls in
#: PyBullet); the table frame puts the tool's centroid here
SPAWN_CENTRE = (0.45, -0.22)


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels (pixel centres at integer coordinates, as OpenCV and ROS use)."""

    fx: float
    fy: float
    cx: float
    cy: float

    @staticmethod
    def parse(text: str) -> Intrinsics:
        """``"fx,fy,cx,cy"`` (four finite numbers, focal lengths positive) or a KetoError."""
        parts = [p.strip() for p in str(text).split(",")]
        if len(parts) != 4:
            raise KetoError(f"--intrinsics must be four numbers fx,fy,cx,cy, got {text!r}")
        try:
            fx, fy, cx, cy = (float(p) for p in parts)
        except ValueError:
            raise KetoError(f"--intrinsics must be four numbers fx,fy,cx,cy, got {text!r}") from None
        if not all(np.isfinite([fx, fy, cx, cy])) or fx <= 0 or fy <= 0:
            raise KetoError(f"--intrinsics needs finite values and positive focal lengths, got {text!r}")
        return Intrinsics(fx, fy, cx, cy)

    def as_list(self) -> list[float]:
        return [self.fx, self.fy, self.cx, self.cy]


#: the Kinect v2 depth camera at 512 x 424 (the values the KETO authors used for their captures)
KINECT_V2 = Intrinsics(372.66, 368.62, 241.20, 214.19)


# ---------------------------------------------------------------------------------------- reading

def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


def _read_bytes(path: Path) -> bytes:
    try:
        return Path(path).read_bytes()
    except IsADirectoryError:
        raise KetoError(f"cannot read {path}: it is a folder") from None
    except OSError as err:
        raise KetoError(f"cannot read {path}: {err.strerror or err}") from None


def load_npy(path: Path) -> np.ndarray:
    """A numeric .npy array (no pickles: a .npy from a stranger must not run code)."""
    import io

    data = _read_bytes(path)
    if not data:
        raise KetoError(f"{path} is empty")
    try:
        array = np.load(io.BytesIO(data), allow_pickle=False)
    except (ValueError, OSError, EOFError) as err:
        raise KetoError(f"{path} is not a readable .npy array ({_first_line(err)})") from None
    if not isinstance(array, np.ndarray):
        raise KetoError(f"{path} holds several arrays (.npz); expected one .npy array")
    return array


def _numeric(array: np.ndarray, path: Path, what: str) -> np.ndarray:
    if array.dtype.names and {"x", "y", "z"} <= set(array.dtype.names):  # a structured cloud
        array = np.stack([array[k].astype(np.float64).ravel() for k in "xyz"], axis=1)
    if array.dtype.kind not in "fiu":
        raise KetoError(f"{path}: {what} must hold real numbers, got dtype {array.dtype}")
    return array.astype(np.float64)


_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def read_ply(path: Path) -> np.ndarray:
    """(N, 3) vertex positions of a PLY file (ascii, binary_little_endian or binary_big_endian).

    Only the ``vertex`` element's ``x``, ``y``, ``z`` are read; other properties (colours,
    normals) and elements (faces) are skipped. Rows with NaN are kept (the caller drops them).
    """
    data = _read_bytes(path)
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise KetoError(f"{path} is not a PLY file (no 'ply' ... 'end_header' header)")
    newline = data.find(b"\n", end)
    body = data[newline + 1:] if newline >= 0 else b""
    try:
        header = data[:end].decode("ascii").splitlines()
    except UnicodeDecodeError:
        raise KetoError(f"{path}: the PLY header is not ASCII") from None
    fmt, elements = None, []  # elements: [name, count, [(name, dtype or None for lists, list types)]]
    for line in header[1:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        try:
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                elements.append([words[1], int(words[2]), []])
            elif words[0] == "property":
                if not elements:
                    raise ValueError("a property before any element")
                if words[1] == "list":
                    elements[-1][2].append((words[4], None, (_PLY_TYPES[words[2]], _PLY_TYPES[words[3]])))
                else:
                    elements[-1][2].append((words[2], _PLY_TYPES[words[1]], None))
        except (IndexError, KeyError, ValueError) as err:
            raise KetoError(f"{path}: malformed PLY header line {line.strip()!r} ({err})") from None
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise KetoError(f"{path}: unsupported PLY format {fmt!r} (expected ascii, binary_little_endian "
                        "or binary_big_endian)")
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise KetoError(f"{path}: the PLY file has no vertex element")
    vertex = elements[names.index("vertex")]
    props = [p[0] for p in vertex[2]]
    if not {"x", "y", "z"} <= set(props):
        raise KetoError(f"{path}: the PLY vertices have no x, y, z properties (they have {', '.join(props)})")
    count = vertex[1]
    if fmt == "ascii":
        lines = body.decode("ascii", errors="replace").splitlines()
        skip = sum(e[1] for e in elements[:names.index("vertex")])
        rows = lines[skip:skip + count]
        if len(rows) < count:
            raise KetoError(f"{path}: the PLY file is truncated ({len(rows)} of {count} vertex lines)")
        if any(p[1] is None for p in vertex[2]):
            raise KetoError(f"{path}: list properties on PLY vertices are not supported")
        table = _ascii_table(rows, len(props), path, "PLY vertex")
        return table[:, [props.index(k) for k in "xyz"]]
    order = "<" if fmt == "binary_little_endian" else ">"
    offset = 0
    for element in elements[:names.index("vertex")]:
        if any(p[1] is None for p in element[2]):
            raise KetoError(f"{path}: a binary PLY element with lists before the vertices is not supported")
        offset += element[1] * sum(np.dtype(p[1]).itemsize for p in element[2])
    if any(p[1] is None for p in vertex[2]):
        raise KetoError(f"{path}: list properties on PLY vertices are not supported")
    dtype = np.dtype([(p[0], order + p[1]) for p in vertex[2]])
    if len(body) < offset + count * dtype.itemsize:
        raise KetoError(f"{path}: the PLY file is truncated ({len(body) - offset} bytes for {count} vertices "
                        f"of {dtype.itemsize} bytes)")
    table = np.frombuffer(body, dtype=dtype, count=count, offset=offset)
    return np.stack([table[k].astype(np.float64) for k in "xyz"], axis=1)


def _ascii_table(rows: list[str], columns: int, path: Path, what: str) -> np.ndarray:
    """(len(rows), columns) floats of whitespace-separated lines, parsed in one go."""
    try:
        values = np.array(" ".join(rows).split(), dtype=np.float64)
    except ValueError:
        raise KetoError(f"{path}: a {what} line holds something that is not a number") from None
    if values.size != len(rows) * columns:
        raise KetoError(f"{path}: {what} lines should hold {columns} numbers each "
                        f"({values.size} numbers on {len(rows)} lines)")
    return values.reshape(len(rows), columns)


_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
              ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}


def read_pcd(path: Path) -> np.ndarray:
    """(N, 3) x, y, z of a PCL ``.pcd`` file (``DATA ascii`` or ``DATA binary``).

    Organised clouds mark missing points with NaN; they are kept here and dropped by the caller.
    ``binary_compressed`` (LZF) is refused with a hint; ``VIEWPOINT`` is ignored, as PCL does
    when it loads points.
    """
    data = _read_bytes(path)
    header: dict[str, list[str]] = {}
    position = 0
    while True:
        newline = data.find(b"\n", position)
        if newline < 0:
            raise KetoError(f"{path} is not a PCD file (no DATA line in its header)")
        line = data[position:newline].decode("ascii", errors="replace").strip()
        position = newline + 1
        if not line or line.startswith("#"):
            continue
        words = line.split()
        header[words[0].upper()] = words[1:]
        if words[0].upper() == "DATA":
            break
        if len(header) > 20:
            raise KetoError(f"{path} is not a PCD file (no DATA line in its header)")
    try:
        fields = header["FIELDS"]
        sizes = [int(s) for s in header["SIZE"]]
        types = [t.upper() for t in header["TYPE"]]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
        points = int(header["POINTS"][0]) if "POINTS" in header else \
            int(header["WIDTH"][0]) * int(header.get("HEIGHT", ["1"])[0])
        mode = header["DATA"][0].lower()
        dtypes = [_PCD_TYPES[(t, s)] for t, s in zip(types, sizes, strict=False)]  # lengths are checked below
    except (KeyError, IndexError, ValueError) as err:
        raise KetoError(f"{path}: malformed PCD header ({type(err).__name__}: {err})") from None
    if not (len(fields) == len(sizes) == len(types) == len(counts)):
        raise KetoError(f"{path}: malformed PCD header (FIELDS, SIZE, TYPE and COUNT differ in length)")
    if not {"x", "y", "z"} <= set(fields):
        raise KetoError(f"{path}: the PCD file has no x, y, z fields (it has {', '.join(fields)})")
    body = data[position:]
    if mode == "ascii":
        columns, start = {}, 0
        for name, count in zip(fields, counts, strict=True):
            columns[name] = start
            start += count
        rows = [r for r in body.decode("ascii", errors="replace").splitlines() if r.strip()]
        if len(rows) < points:
            raise KetoError(f"{path}: the PCD file is truncated ({len(rows)} of {points} point lines)")
        table = _ascii_table(rows[:points], start, path, "PCD point")
        return table[:, [columns[k] for k in "xyz"]]
    if mode == "binary":
        dtype = np.dtype([(name, "<" + dt, (count,)) if count > 1 else (name, "<" + dt)
                          for name, dt, count in zip(fields, dtypes, counts, strict=True)])
        if len(body) < points * dtype.itemsize:
            raise KetoError(f"{path}: the PCD file is truncated ({len(body)} bytes for {points} points "
                            f"of {dtype.itemsize} bytes)")
        table = np.frombuffer(body, dtype=dtype, count=points)
        return np.stack([table[k].astype(np.float64) for k in "xyz"], axis=1)
    if mode == "binary_compressed":
        raise KetoError(f"{path}: PCD 'binary_compressed' is not supported; save it as binary or ascii "
                        "(e.g. pcl_convert_pcd_ascii_binary IN OUT 1)")
    raise KetoError(f"{path}: unknown PCD DATA mode {mode!r} (expected ascii or binary)")


def read_point_cloud(path: Path) -> np.ndarray:
    """(N, 3) finite points of a ``.ply``, ``.pcd`` or ``.npy`` (N x 3) file, in its own frame.

    Non-finite rows (organised clouds' holes) are dropped; a file with none left is an error.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".ply":
        points = read_ply(path)
    elif suffix == ".pcd":
        points = read_pcd(path)
    elif suffix == ".npy":
        points = cloud_from_array(load_npy(path), path)
    else:
        raise KetoError(f"{path}: unknown point cloud format {suffix or '(no extension)'!r} "
                        f"(expected {', '.join(CLOUD_SUFFIXES)})")
    if len(points) == 0:
        raise KetoError(f"{path} holds no points")
    finite = np.all(np.isfinite(points), axis=1)
    if not finite.any():
        raise KetoError(f"{path}: every point is NaN or infinite")
    return points[finite]


def cloud_from_array(array: np.ndarray, path: Path) -> np.ndarray:
    """A loaded .npy as an (N, 3) float cloud (plain N x 3, or a structured array with x, y, z)."""
    array = _numeric(array, path, "a point cloud")
    if array.ndim != 2 or array.shape[1] != 3:
        raise KetoError(f"{path}: a point cloud .npy must have shape (N, 3), got {array.shape}")
    return array


def is_cloud_array(array: np.ndarray) -> bool:
    """Whether a loaded .npy is a point cloud (N x 3, or structured x/y/z) rather than a depth image."""
    if array.dtype.names:
        return {"x", "y", "z"} <= set(array.dtype.names)
    return array.ndim == 2 and array.shape[1] == 3


def read_depth(path: Path, depth_scale: float) -> np.ndarray:
    """(H, W) depth in metres along the optical axis, NaN where a pixel holds no valid reading.

    ``.npy``: a 2-D numeric array times ``depth_scale``; ``.png``: a single-channel 16-bit PNG
    (the usual millimetre encoding: ``depth_scale`` 0.001). See :func:`depth_from_array`.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".npy":
        array = load_npy(path)
    elif suffix == ".png":
        array = _read_png_depth(path)
    else:
        raise KetoError(f"{path}: unknown depth image format {suffix or '(no extension)'!r} "
                        f"(expected {', '.join(DEPTH_SUFFIXES)})")
    return depth_from_array(array, path, depth_scale)


def depth_from_array(array: np.ndarray, path: Path, depth_scale: float) -> np.ndarray:
    """A depth image's array times ``depth_scale``, invalid pixels NaN.

    Zeros, negatives, NaN, inf and readings beyond :data:`MAX_RANGE` are invalid pixels (every
    sensor has some), not errors; an image without a single valid pixel is one.
    """
    if not (np.isfinite(depth_scale) and depth_scale > 0):
        raise KetoError(f"--depth-scale must be a positive number, got {depth_scale}")
    if array.ndim == 3 and array.shape[2] == 1:
        array = array[..., 0]
    array = _numeric(array, path, "a depth image")
    if array.ndim != 2 or min(array.shape) < 8:
        raise KetoError(f"{path}: expected a point cloud (N, 3) or a depth image (H, W), got shape {array.shape}")
    with np.errstate(invalid="ignore", over="ignore"):
        depth = array * depth_scale
        valid = np.isfinite(depth) & (depth > 0) & (depth <= MAX_RANGE)
    if not valid.any():
        raise KetoError(f"{path}: no valid depth pixel (all are NaN, infinite, zero or beyond {MAX_RANGE:g} m "
                        f"at --depth-scale {depth_scale:g})")
    return np.where(valid, depth, np.nan)


def _read_png_depth(path: Path) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as image:
            mode = image.mode
            array = np.asarray(image)
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as err:
        raise KetoError(f"cannot read {path} as a PNG image ({_first_line(err)})") from None
    if mode not in ("I;16", "I;16B", "I;16L", "I") or array.ndim != 2:
        raise KetoError(f"{path}: a depth PNG must be single-channel 16-bit (millimetres), got mode {mode}")
    return array.astype(np.float64)


def read_rgb(path: Path, shape: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) uint8 colour image registered to a depth image of ``shape``."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".npy":
        array = load_npy(path)
        if array.ndim != 3 or array.shape[2] not in (3, 4):
            raise KetoError(f"{path}: an RGB .npy must have shape (H, W, 3), got {array.shape}")
        if array.dtype != np.uint8:
            raise KetoError(f"{path}: an RGB .npy must be uint8, got dtype {array.dtype}")
        array = array[..., :3]
    elif suffix in (".png", ".jpg", ".jpeg"):
        from PIL import Image, UnidentifiedImageError

        try:
            with Image.open(path) as image:
                array = np.asarray(image.convert("RGB"))
        except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as err:
            raise KetoError(f"cannot read {path} as an image ({_first_line(err)})") from None
    else:
        raise KetoError(f"{path}: unknown RGB image format {suffix or '(no extension)'!r} "
                        f"(expected {', '.join(RGB_SUFFIXES)})")
    if array.shape[:2] != tuple(shape):
        raise KetoError(f"{path}: the RGB image is {array.shape[1]}x{array.shape[0]} but the depth image is "
                        f"{shape[1]}x{shape[0]}; they must be registered pixel to pixel")
    return np.ascontiguousarray(array)


# ---------------------------------------------------------------------------------------- writing

def write_ply(path: Path, points: np.ndarray, binary: bool = True) -> None:
    """Write (N, 3) points as a PLY vertex list (float32 binary_little_endian, or ascii)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    fmt = "binary_little_endian" if binary else "ascii"
    header = (f"ply\nformat {fmt} 1.0\ncomment keto\nelement vertex {len(points)}\n"
              "property float x\nproperty float y\nproperty float z\nend_header\n").encode("ascii")
    if binary:
        body = points.astype("<f4").tobytes()
    else:
        body = "".join(f"{x!r} {y!r} {z!r}\n" for x, y, z in points.tolist()).encode("ascii")
    Path(path).write_bytes(header + body)


def write_pcd(path: Path, points: np.ndarray, binary: bool = True) -> None:
    """Write (N, 3) points as an unorganised PCD v0.7 cloud (float32 binary, or ascii)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    mode = "binary" if binary else "ascii"
    header = (f"# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\n"
              f"COUNT 1 1 1\nWIDTH {len(points)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(points)}\n"
              f"DATA {mode}\n").encode("ascii")
    if binary:
        body = points.astype("<f4").tobytes()
    else:
        body = "".join(f"{x!r} {y!r} {z!r}\n" for x, y, z in points.tolist()).encode("ascii")
    Path(path).write_bytes(header + body)


# ------------------------------------------------------------------------------------ geometry

def backproject(depth: np.ndarray, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points (x right, y down, z forward; m) of the valid pixels, and their (row, col).

    ``depth`` is z-depth (along the optical axis, what Kinect and RealSense report), NaN = invalid.
    """
    rows, cols = np.nonzero(np.isfinite(depth))
    z = depth[rows, cols]
    x = (cols - intrinsics.cx) * z / intrinsics.fx
    y = (rows - intrinsics.cy) * z / intrinsics.fy
    return np.column_stack([x, y, z]), np.column_stack([rows, cols])


def project(points: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """(N, 2) pixel coordinates (u = column, v = row) of camera-frame points."""
    points = np.atleast_2d(np.asarray(points, dtype=np.float64))
    z = points[:, 2]
    return np.column_stack([intrinsics.fx * points[:, 0] / z + intrinsics.cx,
                            intrinsics.fy * points[:, 1] / z + intrinsics.cy])


@dataclass(frozen=True)
class Plane:
    """The plane ``normal . p + offset = 0``; ``height(p)`` is the signed distance along ``normal``."""

    normal: np.ndarray  # (3,), unit
    offset: float
    inliers: np.ndarray  # (N,) bool, over the points it was fitted to
    rms: float  # RMS distance of the inliers to the plane (m)

    def height(self, points: np.ndarray) -> np.ndarray:
        return np.asarray(points, dtype=np.float64) @ self.normal + self.offset

    def flipped(self) -> Plane:
        return Plane(-self.normal, -self.offset, self.inliers, self.rms)

    @property
    def coefficients(self) -> list[float]:
        """[a, b, c, d] with a x + b y + c z + d = 0 and (a, b, c) the unit up normal."""
        return [*map(float, self.normal), float(self.offset)]


def fit_plane(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares plane (unit normal, offset) through points: the smallest principal axis."""
    centre = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - centre, full_matrices=False)
    normal = vt[-1]
    return normal, float(-normal @ centre)


def ransac_plane(points: np.ndarray, rng: np.random.Generator, threshold: float = 0.004, iterations: int = 400,
                 score_points: int = 8000, min_fraction: float = 0.1) -> Plane:
    """The dominant plane of a cloud: RANSAC over random triples, then least squares on the inliers.

    All ``iterations`` hypotheses are drawn at once and scored in blocks against at most
    ``score_points`` points (a random subset: the ranking of planes that hold a large share of
    the cloud does not change), so a 200 000-point capture takes tens of milliseconds. The winner
    is refitted twice on its inliers among *all* points. Raises a KetoError when no plane holds
    ``min_fraction`` of the points (no table in view, or a cloud that is only the tool).
    """
    points = np.asarray(points, dtype=np.float64)
    n = len(points)
    if n < 3:
        raise KetoError(f"no table plane found: only {n} points")
    subset = points[rng.choice(n, size=min(n, score_points), replace=False)]
    triples = subset[rng.integers(len(subset), size=(iterations, 3))]
    normals = np.cross(triples[:, 1] - triples[:, 0], triples[:, 2] - triples[:, 0])
    lengths = np.linalg.norm(normals, axis=1)
    good = lengths > 1e-12
    if not good.any():
        raise KetoError("no table plane found: the points are collinear")
    normals = normals[good] / lengths[good, None]
    offsets = -np.einsum("ij,ij->i", normals, triples[good, 0])
    counts = np.empty(len(normals), dtype=np.int64)
    for start in range(0, len(normals), 64):  # (subset x 64) distances at a time bounds the memory
        block = np.abs(subset @ normals[start:start + 64].T + offsets[start:start + 64])
        counts[start:start + 64] = (block < threshold).sum(axis=0)
    best = int(np.argmax(counts))
    normal, offset = normals[best], float(offsets[best])
    for _ in range(2):
        inliers = np.abs(points @ normal + offset) < threshold
        if inliers.sum() < 3:
            break
        normal, offset = fit_plane(points[inliers])
    inliers = np.abs(points @ normal + offset) < threshold
    if inliers.sum() < max(3, min_fraction * n):
        raise KetoError(f"no table plane found: the best plane holds {inliers.sum()} of {n} points "
                        f"({100 * inliers.mean():.1f} %, at least {100 * min_fraction:g} % needed)")
    rms = float(np.sqrt(np.mean((points[inliers] @ normal + offset) ** 2)))
    return Plane(normal, offset, inliers, rms)


def plane_axes(normal: np.ndarray, forward: np.ndarray) -> np.ndarray:
    """3x3 rotation whose rows are the table frame's x, y, z axes in input coordinates.

    z is ``normal``; x is ``forward`` projected onto the plane (another axis if it is nearly
    normal); y = z x x, so the frame is right-handed and never mirrors the tool.
    """
    z = np.asarray(normal, dtype=np.float64) / np.linalg.norm(normal)
    for candidate in (forward, np.array([1.0, 0, 0]), np.array([0, 1.0, 0])):
        x = np.asarray(candidate, dtype=np.float64) - (np.asarray(candidate) @ z) * z
        if np.linalg.norm(x) > 0.3:
            break
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])


def rigid(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """4x4 homogeneous transform ``p -> rotation @ p + translation``."""
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rotation, translation
    return out


def apply(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(..., 3) points through a 4x4 rigid transform."""
    points = np.asarray(points, dtype=np.float64)
    return points @ transform[:3, :3].T + transform[:3, 3]


def invert(transform: np.ndarray) -> np.ndarray:
    rotation = transform[:3, :3].T
    return rigid(rotation, -rotation @ transform[:3, 3])


# -------------------------------------------------------------------------------- segmentation

def point_spacing(points: np.ndarray, rng: np.random.Generator, sample: int = 2000) -> float:
    """Median nearest-neighbour distance (m): the cloud's resolution, which the radii below scale with."""
    if len(points) < 2:
        return 0.0
    probe = points[rng.choice(len(points), size=min(sample, len(points)), replace=False)]
    distance, _ = cKDTree(points).query(probe, k=2)
    return float(np.median(distance[:, 1]))


@dataclass(frozen=True)
class TableGrid:
    """The table's footprint in plane coordinates, rasterised into ``cell``-sized squares.

    ``dense`` marks cells holding at least a quarter of a typical cell's table inliers (so stray
    inliers in clutter beyond the table's edge do not count); ``region`` is the largest connected
    patch of them with small gaps closed and holes filled (where the tool hides the table, or the
    sensor's shadow falls), shrunk by a margin: what stands at the table's edge (a wall, a box,
    the edge itself) is not a tool lying on it.
    """

    low: np.ndarray  # (2,) plane coordinates of cell (0, 0)'s corner
    cell: float
    dense: np.ndarray  # (X, Y) bool
    region: np.ndarray  # (X, Y) bool

    @staticmethod
    def of(xy_inliers: np.ndarray, cell: float, margin: int = 2) -> TableGrid:
        low = xy_inliers.min(axis=0) - 2 * cell
        shape = np.ceil((xy_inliers.max(axis=0) + 2 * cell - low) / cell).astype(int) + 1
        if np.prod(shape) > 25_000_000:
            raise KetoError(f"the table plane spans {shape[0] * cell:.1f} x {shape[1] * cell:.1f} m; "
                            "is the cloud in metres?")
        index = np.floor((xy_inliers - low) / cell).astype(int)
        counts = np.bincount(index[:, 0] * shape[1] + index[:, 1], minlength=int(np.prod(shape))).reshape(shape)
        dense = counts >= max(1.0, 0.25 * np.median(counts[counts > 0]))
        closed = ndimage.binary_closing(dense, structure=np.ones((3, 3)), iterations=2, border_value=0)
        labels, count = ndimage.label(closed)
        region = np.zeros(shape, dtype=bool)
        if count:
            region = ndimage.binary_fill_holes(labels == 1 + int(np.argmax(np.bincount(labels.ravel())[1:])))
            if margin > 0:
                region = ndimage.binary_erosion(region, structure=np.ones((3, 3)), iterations=margin, border_value=0)
        return TableGrid(low, cell, dense, region)

    def cells(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(M, 2) cell indices of points and whether each falls inside the grid."""
        q = np.floor((np.asarray(xy) - self.low) / self.cell).astype(int)
        return q, np.all((q >= 0) & (q < self.dense.shape), axis=1)

    def over(self, xy: np.ndarray) -> np.ndarray:
        """Which points lie over the table region."""
        q, inside = self.cells(xy)
        out = np.zeros(len(q), dtype=bool)
        out[inside] = self.region[q[inside, 0], q[inside, 1]]
        return out

    def surrounded(self, xy: np.ndarray, ring: int = 3) -> float:
        """The share of table cells in a ``ring``-cell band around a set of points.

        A tool lying on the table is surrounded by table; clutter at the edge of the view (a box
        at the table's far end, the floor) is not, which is how a pile of it loses to the tool.
        """
        q, inside = self.cells(xy)
        occupied = np.zeros(self.dense.shape, dtype=bool)
        occupied[q[inside, 0], q[inside, 1]] = True
        band = ndimage.binary_dilation(occupied, structure=np.ones((3, 3)), iterations=ring, border_value=0)
        band &= ~occupied
        share = float(self.dense[band].mean()) if band.any() else 0.0
        return share * float(inside.mean())  # points off the grid are not surrounded by table


def remove_outliers(points: np.ndarray, neighbours: int = 8, spread: float = 2.0) -> np.ndarray:
    """Mask of points whose mean distance to their ``neighbours`` nearest is within mean + spread * std.

    Depth sensors smear object edges into isolated spikes ("flying pixels"); they sit far from
    their neighbours, so this statistical filter drops them before the tool's extent is taken.
    """
    if len(points) <= neighbours:
        return np.ones(len(points), dtype=bool)
    distance, _ = cKDTree(points).query(points, k=neighbours + 1)
    mean = distance[:, 1:].mean(axis=1)
    return mean <= mean.mean() + spread * mean.std()


def clusters(points: np.ndarray, radius: float) -> np.ndarray:
    """Labels of the sets of points connected by hops shorter than ``radius``, largest set 0."""
    if len(points) == 0:
        return np.zeros(0, dtype=int)
    pairs = cKDTree(points).query_pairs(radius, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(points), len(points)))
    _, labels = connected_components(graph, directed=False)
    rank = np.empty(labels.max() + 1, dtype=int)
    rank[np.argsort(-np.bincount(labels), kind="stable")] = np.arange(labels.max() + 1)
    return rank[labels]


def largest_cluster(points: np.ndarray, radius: float) -> np.ndarray:
    """Mask of the largest set of points connected by hops shorter than ``radius``."""
    return clusters(points, radius) == 0


def tool_groups(points: np.ndarray, radius: float, join: float, min_points: int) -> np.ndarray:
    """Labels (-1: dropped) grouping the pieces of objects, the group with the most points 0.

    Points connected by hops under ``radius`` form pieces; pieces under ``min_points`` are noise.
    A depth sensor loses dark, shiny or thin parts (a crimper's joint, a hammer's neck), which cuts
    one tool into pieces, so pieces whose gap is under ``join`` are grouped again.
    """
    labels = clusters(points, radius)
    sizes = np.bincount(labels, minlength=1)
    keep = sizes[labels] >= min_points
    out = np.full(len(points), -1)
    if not keep.any():
        return out
    pieces = labels[keep]
    # one representative per (piece, join/2 voxel) keeps the pair search small
    voxel = np.floor(points[keep] / (join / 2)).astype(np.int64)
    _, first = np.unique(np.column_stack([pieces, voxel]), axis=0, return_index=True)
    reps, rep_piece = points[keep][first], pieces[first]
    pairs = cKDTree(reps).query_pairs(join, output_type="ndarray")
    count = int(pieces.max()) + 1
    graph = coo_matrix((np.ones(len(pairs)), (rep_piece[pairs[:, 0]], rep_piece[pairs[:, 1]])), shape=(count, count))
    _, group_of_piece = connected_components(graph, directed=False)
    groups = group_of_piece[pieces]
    rank = np.empty(groups.max() + 1, dtype=int)
    rank[np.argsort(-np.bincount(groups), kind="stable")] = np.arange(groups.max() + 1)
    out[keep] = rank[groups]
    return out


@dataclass(frozen=True)
class Segmentation:
    """The result of :func:`segment_tool`; the masks are over the input points."""

    plane: Plane  # oriented: the normal points up (towards the sensor)
    table_from_input: np.ndarray  # 4x4: input frame -> table frame (tool centroid at SPAWN_CENTRE)
    tool: np.ndarray  # (N,) bool: the tool's points
    candidates: np.ndarray  # (N,) bool: in the height band over the table (before outliers, groups)
    spacing: float  # median point spacing on the table (m)
    grid: TableGrid  # the table's footprint, in the table frame's x, y before its translation
    surrounded: float  # share of table around the chosen group (1: lying well inside the table)

    def tool_points(self, points: np.ndarray) -> np.ndarray:
        """The tool's points in the table frame."""
        return apply(self.table_from_input, points[self.tool])


def segment_tool(points: np.ndarray, rng: np.random.Generator, *, viewpoint: np.ndarray | None = None,
                 forward: np.ndarray | None = None, min_height: float = 0.005, max_height: float = 0.3,
                 plane_threshold: float = 0.004, join: float = 0.03,
                 border: np.ndarray | None = None) -> Segmentation:
    """Find the table plane and the tool on it, and the transform into the table frame.

    Args:
        points: (N, 3) finite points in the input frame (m).
        rng: drives RANSAC and the spacing estimate.
        viewpoint: the sensor's position in the input frame (the origin for a back-projected depth
            image); the plane's normal is turned towards it. Without one (a cloud of unknown
            origin) the normal is turned to the side holding more points over the table: a view
            from above cannot see under the table top.
        forward: the input direction that becomes the table frame's +x (default: input +x). For a
            depth image, image up (-y), as in the simulator's camera.
        min_height, max_height: the band above the plane (m) where tool points are looked for.
        plane_threshold: RANSAC inlier distance (m).
        join: pieces closer than this (m) are one object (see :func:`tool_groups`).
        border: (N,) distance (m, at the point's depth) of each point's pixel from the image's
            border, for depth images.

    The tool is the largest group of pieces that lies surrounded by table (at least half of a
    3-cell band around it is table) and does not reach the image's border (clutter at the
    table's far end, cut off by the view, shows the table between its parts and so passes for
    being on it), or the largest group if none qualifies. "Reaches the border" means comes within
    the table footprint's margin (:class:`TableGrid`, 2 cells) plus 3 point spacings of it, since
    the margin has already cut the group's outermost points.
    """
    points = np.asarray(points, dtype=np.float64)
    forward = np.array([1.0, 0, 0]) if forward is None else np.asarray(forward, dtype=np.float64)
    plane = ransac_plane(points, rng, threshold=plane_threshold)
    spacing = point_spacing(points[plane.inliers], rng)
    cell = max(0.01, 4 * spacing)
    height = plane.height(points)
    if viewpoint is not None:
        up = plane.height(np.asarray(viewpoint, dtype=np.float64)[None])[0] > 0
    else:
        xy = points @ plane_axes(plane.normal, forward)[:2].T
        over = TableGrid.of(xy[plane.inliers], cell).over(xy)
        up = np.sum(over & (height > min_height) & (height < max_height)) >= \
            np.sum(over & (-height > min_height) & (-height < max_height))
    if not up:
        plane, height = plane.flipped(), -height
    rotation = plane_axes(plane.normal, forward)
    xy = points @ rotation[:2].T
    grid = TableGrid.of(xy[plane.inliers], cell)
    candidates = grid.over(xy) & (height > min_height) & (height < max_height)
    index = np.nonzero(candidates)[0]
    index = index[remove_outliers(points[index])]
    groups = tool_groups(points[index], radius=max(0.01, 4 * spacing), join=join,
                         min_points=max(5, int(round((0.01 / max(spacing, 1e-4)) ** 2))))
    top = int(groups.max()) if len(groups) else -1
    chosen, share = -1, 0.0
    for label in range(min(10, top + 1)):
        members = index[groups == label]
        around = grid.surrounded(xy[members])
        if around >= 0.5 and (border is None or border[members].min() > 2 * cell + 3 * spacing):
            chosen, share = label, around
            break
    if chosen < 0 and top >= 0:
        chosen, share = 0, grid.surrounded(xy[index[groups == 0]])
    tool = np.zeros(len(points), dtype=bool)
    if chosen >= 0:
        tool[index[groups == chosen]] = True
    if tool.sum() < 10:
        where = f"the table is {plane.offset:.3f} m from the sensor; " if viewpoint is not None else ""
        raise KetoError(f"no tool found above the table plane: {int(candidates.sum())} points stand "
                        f"{1000 * min_height:g}-{1000 * max_height:g} mm above it over the table "
                        f"({where}check the depth scale and --min-height)")
    return Segmentation(plane, table_transform(rotation, plane.offset, points[tool]), tool, candidates, spacing,
                        grid, share)


def table_transform(rotation: np.ndarray, offset: float, tool_points: np.ndarray) -> np.ndarray:
    """4x4 input -> table frame: ``rotation``'s rows as axes, the plane at z = 0 (``offset`` is the
    plane's signed offset along the up normal) and the tool's centroid at :data:`SPAWN_CENTRE`."""
    centroid = np.asarray(tool_points, dtype=np.float64) @ rotation.T
    translation = np.array([SPAWN_CENTRE[0], SPAWN_CENTRE[1], offset])
    translation[:2] -= centroid[:, :2].mean(axis=0)
    return rigid(rotation, translation)


def image_mask(pixels: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) bool image with the given (row, col) pixels set."""
    mask = np.zeros(shape, dtype=bool)
    mask[pixels[:, 0], pixels[:, 1]] = True
    return mask


def table_image_region(table_px: np.ndarray) -> np.ndarray:
    """The table as seen in the image: its inlier pixels, gaps closed, largest patch, holes filled."""
    closed = ndimage.binary_closing(table_px, structure=np.ones((3, 3)), iterations=2, border_value=0)
    labels, count = ndimage.label(closed)
    if count == 0:
        return closed
    return ndimage.binary_fill_holes(labels == 1 + int(np.argmax(np.bincount(labels.ravel())[1:])))


def table_colour(rgb: np.ndarray, table_px: np.ndarray | None = None, step: int = 4, window: int = 11,
                 sigma: float = 8.0) -> np.ndarray:
    """(H, W, 3) the table's colour behind every pixel.

    First a median over ``window * step`` pixels (on a ``step``-times smaller image): it ignores a
    thin tool but follows the light's fall-off and large soft shadows. With ``table_px`` (pixels
    known to be table), a second pass averages, with Gaussian weights of ``sigma`` pixels, only
    those table pixels that the first pass does not flag as tool-coloured: inside the bend of a
    large tool, where the tool fills most of the median's window, the first pass is too dark.
    """
    rgb = rgb.astype(np.float64)
    small = rgb[::step, ::step]
    background = np.stack([ndimage.median_filter(small[..., c], size=window, mode="nearest") for c in range(3)],
                          axis=-1)
    full = np.repeat(np.repeat(background, step, axis=0), step, axis=1)[:rgb.shape[0], :rgb.shape[1]]
    first = np.stack([ndimage.uniform_filter(full[..., c], step) for c in range(3)], axis=-1)
    if table_px is None:
        return first
    brightness, chroma = colour_contrast(rgb, first)
    odd = (np.abs(brightness - 1) > 0.15) | (chroma > 15)
    clean = table_px & ~ndimage.binary_dilation(odd, structure=np.ones((3, 3)), iterations=2)
    weight = ndimage.gaussian_filter(clean.astype(np.float64), sigma)
    second = np.stack([ndimage.gaussian_filter(rgb[..., c] * clean, sigma) for c in range(3)], axis=-1)
    second /= np.maximum(weight, 1e-12)[..., None]
    return np.where((weight > 0.05)[..., None], second, first)


def colour_contrast(rgb: np.ndarray, background: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(brightness, chroma): how each pixel differs from the table colour behind it.

    ``brightness`` is the pixel's colour as a multiple of the table's (1 on the table, about
    0.8-0.95 in a shadow, under 0.5 on black plastic); ``chroma`` (0-255) is what is left after
    that scaling, so a shadow (same hue, darker) has almost none and a coloured part a lot.
    """
    rgb = rgb.astype(np.float64)
    brightness = (rgb * background).sum(axis=-1) / np.maximum((background * background).sum(axis=-1), 1e-9)
    chroma = np.linalg.norm(rgb - brightness[..., None] * background, axis=-1)
    return brightness, chroma


def recover_from_colour(rgb: np.ndarray, tool_px: np.ndarray, table_px: np.ndarray, *, halo: int = 0,
                        darker: float = 0.7, chroma: float | None = None) -> np.ndarray:
    """Pixels of the tool that the depth missed but the colour image shows: (H, W) bool.

    Depth sensors lose thin, flat, dark or shiny parts (a fork's tines, a crimper's metal joint,
    a handle at the table's height) that stand out in colour. A pixel looks like tool when it is
    less than ``darker`` times as bright as the table behind it (deeper than any soft shadow) or
    its :func:`colour_contrast` chroma exceeds ``chroma`` (default: 10 times the table's median,
    at least 15). Such pixels are recovered when they form a patch attached to the depth's tool
    (``tool_px``) that lies wholly on the table: a patch reaching the table's edge or the image
    border (a cable running off the table) is no part of a tool lying on it. Pixels within
    ``halo`` of the depth's tool are never added themselves (for a colour image that is not
    quite registered to the depth), though they link a patch to the tool.
    """
    brightness, contrast = colour_contrast(rgb, table_colour(rgb, table_px & ~tool_px))
    region = table_image_region(table_px)
    if chroma is None:
        chroma = max(15.0, 10 * float(np.median(contrast[table_px & region]))) if (table_px & region).any() else 15.0
    colour = ((brightness < darker) | (contrast > chroma)) & region
    near = ndimage.binary_dilation(tool_px, structure=np.ones((3, 3)), iterations=halo) if halo > 0 else tool_px
    eight = np.ones((3, 3))
    labels, count = ndimage.label(colour & ~near, structure=eight)
    if count == 0:
        return np.zeros_like(tool_px)
    # attached: a patch in the same connected blob of (colour | tool) as the depth's tool
    blobs, _ = ndimage.label(colour | tool_px, structure=eight)
    tool_blobs = np.unique(blobs[tool_px])
    attached = np.zeros(count + 1, dtype=bool)
    attached[np.unique(labels[np.isin(blobs, tool_blobs[tool_blobs > 0]) & (labels > 0)])] = True
    outside = ~region
    outside[0, :] = outside[-1, :] = outside[:, 0] = outside[:, -1] = True
    attached[np.unique(labels[ndimage.binary_dilation(outside, structure=eight) & (labels > 0)])] = False
    attached[0] = False
    return attached[labels]


def pixels_on_plane(pixels: np.ndarray, plane: Plane, intrinsics: Intrinsics) -> np.ndarray:
    """Camera-frame points where the rays of (row, col) pixels meet the plane."""
    rays = np.column_stack([(pixels[:, 1] - intrinsics.cx) / intrinsics.fx,
                            (pixels[:, 0] - intrinsics.cy) / intrinsics.fy, np.ones(len(pixels))])
    t = -plane.offset / (rays @ plane.normal)
    return rays * t[:, None]


def resample(points: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """Exactly ``count`` points drawn from ``points``: without replacement when there are enough
    (as the simulator's camera draws its 1024 from the tool's pixels), with replacement otherwise."""
    index = rng.choice(len(points), size=count, replace=len(points) < count)
    return points[index]


def tool_extent(points: np.ndarray) -> tuple[float, float]:
    """(length, width) in m of a table-frame cloud along its principal axes in the plane."""
    xy = points[:, :2] - points[:, :2].mean(axis=0)
    _, vecs = np.linalg.eigh(xy.T @ xy)
    spans = np.ptp(xy @ vecs, axis=0)
    return float(spans[1]), float(spans[0])


__all__ = ["KINECT_V2", "MAX_RANGE", "SPAWN_CENTRE", "Intrinsics", "Plane", "Segmentation", "TableGrid", "apply",
           "backproject", "cloud_from_array", "clusters", "colour_contrast", "depth_from_array", "fit_plane",
           "image_mask", "invert", "is_cloud_array", "largest_cluster", "load_npy", "pixels_on_plane", "plane_axes",
           "point_spacing", "project", "ransac_plane", "read_depth", "read_pcd", "read_ply", "read_point_cloud",
           "read_rgb", "recover_from_colour", "remove_outliers", "resample", "rigid", "segment_tool", "table_colour",
           "table_image_region", "table_transform", "tool_extent", "tool_groups", "write_pcd", "write_ply"]
