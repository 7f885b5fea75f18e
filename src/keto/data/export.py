"""Exporting a dataset: one ``.npz`` of stacked arrays, or a LeRobot-style folder.

The LeRobot layout follows LeRobotDataset v2.1 (``meta/info.json``, ``meta/episodes.jsonl``,
``meta/tasks.jsonl``, ``meta/episodes_stats.jsonl``, ``data/chunk-000/episode_000000.parquet``).
A keto episode is a single decision, so each LeRobot episode has exactly one frame (``fps`` 1,
``timestamp`` 0): the observation (point cloud, target and receiver points), the action (grasp
x, y, z, yaw and final pose x_T, y_T, theta_T), the keypoints, the outcome (``next.success``,
``next.reward`` = success, ``next.done`` = true) and every numeric measurement of the task as
``measurement.<name>`` (its declared shape; scalars as ``[1]``). Text measurements (``detail``...)
go to ``meta/episodes.jsonl`` under ``measurements``. Floats are float32, as LeRobot expects; the
``npz`` export keeps keto's own dtypes and holds every field of the dataset, measurements included.

Parquet needs ``pyarrow``, which keto does not depend on. Without it the per-episode tables are
written as ``.npz`` files (same column names, one row) in the same folder structure, and
``meta/info.json`` says so (``data_path`` ends in ``.npz``, ``keto.data_format`` is ``npz``).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
from pathlib import Path
from typing import Any

import numpy as np

from keto import __version__
from keto.data.schema import Schema
from keto.data.store import Dataset, fsync_dir
from keto.errors import KetoError

EXPORT_FORMATS = ("npz", "lerobot")
LEROBOT_VERSION = "v2.1"
CHUNKS_SIZE = 1000
ACTION_NAMES = ["grasp_x", "grasp_y", "grasp_z", "grasp_yaw", "x_T", "y_T", "theta_T"]
#: the LeRobot feature dtype of a measurement of each declared dtype (text goes to episodes.jsonl)
LEROBOT_DTYPES = {"float64": "float32", "int64": "int64", "bool": "bool"}


def export_npz(ds: Dataset, out: Path) -> Path:
    """Every episode as stacked arrays, sorted by seed, in one compressed ``.npz`` (written
    atomically). ``meta`` holds ``dataset.json`` as a JSON string."""
    out = Path(out)
    _check_file_out(out)
    arrays = ds.arrays(None)
    arrays["family"] = np.array([_family(t) for t in arrays["tool"]], dtype=str)
    arrays["meta"] = np.array(json.dumps(ds.meta))
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(out.parent if str(out.parent) else Path("."))
    return out


def _family(tool: str) -> str:
    from keto.data.store import tool_family

    return tool_family(tool)


def _check_file_out(out: Path) -> None:
    if out.exists() and out.is_dir():
        raise KetoError(f"--out {out} is a folder, expected a file path")
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise KetoError(f"output folder {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise KetoError(f"output folder {parent} is not writable")


def _task_text(task: str) -> str:
    """A sentence for ``tasks.jsonl``: the task module's summary line."""
    try:
        from keto.tasks import TASKS

        doc = sys.modules[TASKS[task].__module__].__doc__ or ""
        first = doc.strip().splitlines()[0].strip()
        return first or task
    except Exception:
        return task


def _features(points: int, schema: Schema) -> dict[str, dict[str, Any]]:
    def f(dtype: str, shape: list[int], names: Any = None) -> dict[str, Any]:
        return {"dtype": dtype, "shape": shape, "names": names}

    return {
        "observation.points": f("float32", [points, 3], ["point", "xyz"]),
        "observation.target": f("float32", [3], ["x", "y", "z"]),
        "observation.receiver": f("float32", [3], ["x", "y", "z"]),
        "action": f("float32", [7], ACTION_NAMES),
        "keypoints": f("float32", [3, 3], ["keypoint", "xyz"]),
        "next.reward": f("float32", [1]),
        "next.success": f("bool", [1]),
        "next.done": f("bool", [1]),
        "grasped": f("bool", [1]),
        "seed": f("int64", [1]),
        "timestamp": f("float32", [1]),
        "frame_index": f("int64", [1]),
        "episode_index": f("int64", [1]),
        "index": f("int64", [1]),
        "task_index": f("int64", [1]),
        **{f"measurement.{m.name}": f(LEROBOT_DTYPES[m.dtype], list(m.shape) or [1])
           for m in schema.measurements if m.dtype in LEROBOT_DTYPES},
    }


def _frame(a: dict[str, np.ndarray], i: int, schema: Schema) -> dict[str, np.ndarray]:
    """Episode ``i`` as a one-frame table: column -> array with a leading frame axis of 1."""
    success = bool(a["success"][i])
    return {
        "observation.points": a["points"][i][None].astype(np.float32),
        "observation.target": a["target"][i][None].astype(np.float32),
        "observation.receiver": a["receiver"][i][None].astype(np.float32),
        "action": a["action"][i][None].astype(np.float32),
        "keypoints": a["keypoints"][i][None].astype(np.float32),
        "next.reward": np.array([float(success)], dtype=np.float32),
        "next.success": np.array([success]),
        "next.done": np.array([True]),
        "grasped": np.array([bool(a["grasped"][i])]),
        "seed": np.array([int(a["seed"][i])], dtype=np.int64),
        "timestamp": np.array([0.0], dtype=np.float32),
        "frame_index": np.array([0], dtype=np.int64),
        "episode_index": np.array([i], dtype=np.int64),
        "index": np.array([i], dtype=np.int64),
        "task_index": np.array([0], dtype=np.int64),
        **{f"measurement.{m.name}": np.asarray(a[m.name][i], dtype=LEROBOT_DTYPES[m.dtype]).reshape((1, *m.shape))
           for m in schema.measurements if m.dtype in LEROBOT_DTYPES},
    }


def _stats(frame: dict[str, np.ndarray]) -> dict[str, dict[str, list]]:
    """Per-episode statistics over frames (points: per xyz channel over every point)."""
    out = {}
    for name, value in frame.items():
        v = value.astype(np.float64)
        axes = (0, 1) if name == "observation.points" else (0,)
        out[name] = {"min": np.min(v, axis=axes).tolist(), "max": np.max(v, axis=axes).tolist(),
                     "mean": np.mean(v, axis=axes).tolist(), "std": np.std(v, axis=axes).tolist(),
                     "count": [int(value.shape[0])]}
    return out


def _write_parquet(path: Path, frame: dict[str, np.ndarray]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    columns = {}
    for name, value in frame.items():
        if value.ndim == 1:
            columns[name] = pa.array(value)
            continue
        flat = pa.array(value.reshape(-1))
        for size in reversed(value.shape[1:]):  # nested fixed-size lists, innermost first
            flat = pa.FixedSizeListArray.from_arrays(flat, size)
        columns[name] = flat
    pq.write_table(pa.table(columns), path)


def export_lerobot(ds: Dataset, out: Path, parquet: bool | None = None) -> Path:
    """Write a LeRobot v2.1-style folder at ``out`` (which must not exist or be empty).

    ``parquet`` None uses parquet when pyarrow is installed, else ``.npz`` tables. The folder is
    built under a temporary name next to ``out`` and renamed into place when complete."""
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise KetoError(f"--out {out} exists and is not an empty folder")
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise KetoError(f"output folder {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise KetoError(f"output folder {parent} is not writable")
    if parquet is None:
        try:
            import pyarrow.parquet  # noqa: F401

            parquet = True
        except ImportError:
            parquet = False
    elif parquet:
        try:
            import pyarrow.parquet  # noqa: F401
        except ImportError:
            raise KetoError("parquet output needs pyarrow, which is not installed") from None
    a = ds.arrays(None)
    n = len(a["seed"])
    if n == 0:
        raise KetoError(f"{ds.root} holds no episodes")
    ext = "parquet" if parquet else "npz"
    task = ds.meta["task"]
    task_text = _task_text(task)
    tmp = parent / f".{out.name}.{os.getpid()}.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    try:
        (tmp / "meta").mkdir(parents=True)
        episodes, stats = [], []
        for i in range(n):
            chunk = i // CHUNKS_SIZE
            folder = tmp / "data" / f"chunk-{chunk:03d}"
            folder.mkdir(parents=True, exist_ok=True)
            frame = _frame(a, i, ds.schema)
            path = folder / f"episode_{i:06d}.{ext}"
            if parquet:
                _write_parquet(path, frame)
            else:
                np.savez_compressed(path, **frame)
            episodes.append({"episode_index": i, "tasks": [task_text], "length": 1, "seed": int(a["seed"][i]),
                             "tool": str(a["tool"][i]), "tool_family": _family(str(a["tool"][i])),
                             "success": bool(a["success"][i]), "grasped": bool(a["grasped"][i]),
                             "failure": str(a["failure"][i]),
                             "measurements": {m.name: a[m.name][i].tolist() for m in ds.schema.measurements
                                              if m.dtype not in LEROBOT_DTYPES}})
            stats.append({"episode_index": i, "stats": _stats(frame)})
        info = {
            "codebase_version": LEROBOT_VERSION,
            "robot_type": "franka_panda",
            "total_episodes": n,
            "total_frames": n,
            "total_tasks": 1,
            "total_videos": 0,
            "total_chunks": math.ceil(n / CHUNKS_SIZE),
            "chunks_size": CHUNKS_SIZE,
            "fps": 1,
            "splits": {"train": f"0:{n}"},
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}." + ext,
            "video_path": None,
            "features": _features(int(a["points"].shape[1]), ds.schema),
            "keto": {"data_format": ext, "keto_version": __version__, "source": str(ds.root),
                     "task": task, "policy": ds.meta["policy"], "policy_version": ds.meta.get("policy_version"),
                     "tools": ds.meta["tools"], "layout": ds.meta.get("layout"),
                     "measurements": ds.schema.to_json(),
                     "note": "one frame per episode (a single grasp + final-pose decision); "
                             + ("" if parquet else "tables are .npz (pyarrow not installed), one row each; ")
                             + "action = grasp x, y, z, yaw, x_T, y_T, theta_T; "
                               "keypoints rows = grasp, function, effect point"},
        }
        (tmp / "meta" / "info.json").write_text(json.dumps(info, indent=4) + "\n")
        (tmp / "meta" / "tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": task_text}) + "\n")
        (tmp / "meta" / "episodes.jsonl").write_text("".join(json.dumps(e) + "\n" for e in episodes))
        (tmp / "meta" / "episodes_stats.jsonl").write_text("".join(json.dumps(s) + "\n" for s in stats))
        if out.exists():
            out.rmdir()  # empty, checked above
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def export(ds: Dataset, fmt: str, out: Path) -> Path:
    if fmt == "npz":
        return export_npz(ds, out)
    if fmt == "lerobot":
        return export_lerobot(ds, out)
    raise KetoError(f"unknown export format {fmt!r} (expected one of {', '.join(EXPORT_FORMATS)})")
