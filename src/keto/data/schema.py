"""The columns of a dataset: the fields every episode has, then its task's measurements.

Every episode stores the observation, the action and the outcome (:data:`FIELDS`). What an
episode measures besides that is declared by its task (:func:`keto.env.measurements`), so a
dataset's :class:`Schema` comes from its task: each measurement becomes a column of its declared
dtype and per-episode shape. An episode that did not measure something (a grasp that failed
before the tool acted, say) holds the measurement's fill value, :data:`FILL`:

========  =======
dtype     fill
========  =======
float64   NaN
int64     -1
bool      False
str       ``""``
========  =======

A bool column therefore cannot tell "not measured" from False; a task that needs the difference
declares an int64 measurement instead.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from keto.tasks.base import Measurement

#: numeric fields of every episode: name -> (dtype, shape of one episode's value; None = taken from the data)
NUMERIC_FIELDS: dict[str, tuple[type, tuple[int | None, ...]]] = {
    "seed": (np.int64, ()),
    "episode": (np.int64, ()),
    "points": (np.float32, (None, 3)),
    "keypoints": (np.float64, (3, 3)),
    "grasp": (np.float64, (4,)),
    "final_pose": (np.float64, (3,)),
    "action": (np.float64, (7,)),
    "target": (np.float32, (3,)),
    "receiver": (np.float32, (3,)),
    "success": (np.bool_, ()),
    "grasped": (np.bool_, ()),
    "seconds": (np.float64, ()),
}
#: text fields of every episode, stored as UTF-8 fixed-length bytes (so they can be checksummed too)
STRING_FIELDS = ("tool", "failure", "task", "policy", "policy_version")
#: the fields every episode of every task has (a dataset adds its task's measurements)
FIELDS = tuple(NUMERIC_FIELDS) + STRING_FIELDS
#: fields that vary from run to run (wall-clock), so never compared between runs
WALL_CLOCK_FIELDS = ("seconds",)
#: what a measurement's column holds for an episode that did not measure it, per declared dtype
FILL: dict[str, Any] = {"float64": np.nan, "int64": -1, "bool": False, "str": ""}
#: names a measurement cannot take: the fixed fields, and ``family`` (derived from ``tool`` on reading)
RESERVED = (*FIELDS, "family")


@dataclass(frozen=True)
class Schema:
    """The columns of one dataset: :data:`FIELDS`, then ``measurements`` in declared order."""

    measurements: tuple[Measurement, ...]

    def __post_init__(self) -> None:
        seen: set[str] = set()
        for m in self.measurements:
            if m.name in RESERVED or m.name in seen:
                raise ValueError(f"measurement {m.name!r} clashes with another field of the same name")
            if m.dtype not in FILL:
                raise ValueError(f"measurement {m.name!r} has dtype {m.dtype!r} (expected one of {', '.join(FILL)})")
            if not isinstance(m.shape, tuple) or any(not isinstance(d, int) or d < 1 for d in m.shape):
                raise ValueError(f"measurement {m.name!r} has shape {m.shape!r} (expected a tuple of positive ints)")
            seen.add(m.name)

    @classmethod
    def for_task(cls, task: str) -> Schema:
        """The columns of a dataset of ``task``: what :func:`keto.env.measurements` declares."""
        # keto.env loads the simulator; only collecting needs it, reading takes the schema from dataset.json
        from keto.env import measurements

        return cls(tuple(measurements(task)))

    # -- columns ------------------------------------------------------------------------------------
    @cached_property
    def numeric(self) -> dict[str, tuple[np.dtype, tuple[int | None, ...]]]:
        """Numeric columns: name -> (dtype, per-episode shape; None = taken from the data)."""
        out = {name: (np.dtype(dtype), shape) for name, (dtype, shape) in NUMERIC_FIELDS.items()}
        out.update({m.name: (np.dtype(m.dtype), m.shape) for m in self.measurements if m.dtype != "str"})
        return out

    @cached_property
    def strings(self) -> dict[str, tuple[int, ...]]:
        """Text columns: name -> per-episode shape."""
        out: dict[str, tuple[int, ...]] = {name: () for name in STRING_FIELDS}
        out.update({m.name: m.shape for m in self.measurements if m.dtype == "str"})
        return out

    @cached_property
    def fields(self) -> tuple[str, ...]:
        """Every column, the fixed fields first."""
        return FIELDS + tuple(m.name for m in self.measurements)

    def names(self) -> tuple[str, ...]:
        """The measurements' names."""
        return tuple(m.name for m in self.measurements)

    # -- dataset.json and part attributes ----------------------------------------------------------------
    def to_json(self) -> list[dict[str, Any]]:
        return [{"name": m.name, "shape": list(m.shape), "dtype": m.dtype} for m in self.measurements]

    @classmethod
    def from_json(cls, doc: Any) -> Schema:
        """The schema :meth:`to_json` wrote; ValueError (with the reason) for anything else."""
        if not isinstance(doc, list):
            raise ValueError(f"measurements must be a list, got {type(doc).__name__}")
        out = []
        for item in doc:
            if not isinstance(item, dict) or set(item) != {"name", "shape", "dtype"} \
                    or not isinstance(item["name"], str) or not isinstance(item["shape"], list) \
                    or not isinstance(item["dtype"], str):
                raise ValueError(f"malformed measurement {item!r}")
            out.append(Measurement(item["name"], tuple(item["shape"]), item["dtype"]))
        return cls(tuple(out))

    def describe(self) -> str:
        """``slip, detail (str), moved (3)``: the measurements in one line."""
        def one(m: Measurement) -> str:
            extra = [", ".join(map(str, m.shape))] if m.shape else []
            extra += [m.dtype] if m.dtype != "float64" else []
            return f"{m.name} ({'; '.join(extra)})" if extra else m.name

        return ", ".join(one(m) for m in self.measurements) or "none"

    # -- records ----------------------------------------------------------------------------------------
    def row(self, record: dict[str, Any], task: str) -> dict[str, Any]:
        """One part row of a dataset of ``task`` from a :meth:`keto.evaluation.Runner.episode`
        record made with ``keep_data``.

        A measurement the record does not hold (or holds as None) gets its :data:`FILL`; one of
        the wrong shape, or one its dtype cannot hold exactly (2.5 as an int64), is a bug in the
        task that measured it and raises ValueError."""
        action = np.asarray(record["action"], dtype=np.float64).reshape(7)
        row: dict[str, Any] = {
            "seed": int(record["seed"]),
            "episode": int(record["episode"]),
            "points": np.asarray(record["points"], dtype=np.float32),
            "keypoints": np.asarray(record["keypoints"], dtype=np.float64).reshape(3, 3),
            "grasp": np.array([action[0], action[1], action[2], float(record["grasp_yaw"])], dtype=np.float64),
            "final_pose": action[4:7].copy(),
            "action": action,
            "target": np.asarray(record["target"], dtype=np.float32).reshape(3),
            "receiver": np.asarray(record["receiver"], dtype=np.float32).reshape(3),
            "success": bool(record["success"]),
            "grasped": bool(record["grasped"]),
            "seconds": float(record.get("seconds", np.nan)),
            "tool": str(record["tool"]),
            "failure": "" if record.get("failure") is None else str(record["failure"]),
            "task": task,
            "policy": str(record["policy"]),
            "policy_version": str(record["policy_version"]),
        }
        if row["points"].ndim != 2 or row["points"].shape[1] != 3:
            raise ValueError(f"points must be (N, 3), got {row['points'].shape}")
        for m in self.measurements:
            row[m.name] = measured_value(m, record.get(m.name))
        return row


def measured_value(m: Measurement, value: Any) -> np.ndarray:
    """``value`` as measurement ``m``'s column entry (see :meth:`Schema.row`)."""
    if value is None:
        return np.full(m.shape, FILL[m.dtype], dtype=str if m.dtype == "str" else m.dtype)
    if m.dtype == "str":
        arr = np.asarray(value, dtype=str)
        if arr.shape != m.shape:
            raise ValueError(f"measurement {m.name!r} has shape {arr.shape}, declared {m.shape}")
        return arr
    arr = np.asarray(value)
    if arr.dtype.kind not in "biuf":
        raise ValueError(f"measurement {m.name!r} must be numbers, got {value!r}")
    if arr.shape != m.shape:
        raise ValueError(f"measurement {m.name!r} has shape {arr.shape}, declared {m.shape}")
    cast = arr.astype(m.dtype)
    if m.dtype != "float64" and not np.array_equal(cast, arr):
        raise ValueError(f"measurement {m.name!r} = {value!r} is not exactly representable as {m.dtype}")
    return cast


def record_to_row(record: dict[str, Any], task: str) -> dict[str, Any]:
    """One part row of a dataset of ``task`` from a :meth:`keto.evaluation.Runner.episode`
    record made with ``keep_data`` (see :meth:`Schema.row`)."""
    return Schema.for_task(task).row(record, task)


def stack_strings(values: Sequence[Any]) -> np.ndarray:
    """Per-episode strings (or string arrays) as one UTF-8 fixed-width bytes array."""
    encoded = np.char.encode(np.array([np.asarray(v, dtype=str) for v in values]), "utf-8")
    return encoded if encoded.dtype.itemsize else encoded.astype("S1")
