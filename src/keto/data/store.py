"""The on-disk episode store: a folder of per-worker shards of small, immutable HDF5 part files.

Layout of a dataset folder ``DIR``::

    DIR/dataset.json                     what was collected (task and the columns its measurements
                                         need, policy, tools, config, keto version)
    DIR/index.json                       seed -> shard/part/row, a cache rebuilt from the parts at will
    DIR/.lock                            held (flock) by the one collector writing DIR
    DIR/shards/shard-000/part-000001.h5  one episode, or a merged batch of episodes
    DIR/shards/shard-000/.lock           held by the one process writing this shard
    DIR/shards/shard-001/...

**The parts are the truth.** A part is written under a temporary name (``*.h5.tmp``), flushed,
fsync'ed, closed and only then renamed into place with :func:`os.replace` (and the folder
fsync'ed), so a part file that exists under its final name is complete; a SIGKILL leaves at
worst a ``*.tmp`` file, which the next collector removes. A part is never modified after the
rename. Every dataset in a part is chunked, compressed (gzip) and checksummed (Fletcher-32), so
garbage written into a part, or a truncated part, fails to read instead of giving wrong numbers.

A worker writes each finished episode as its own part straight away (so a kill loses at most
the episodes in flight) and, every ``part_size`` episodes, merges its single-episode parts into
one bigger part whose ``supersedes`` attribute names them; it then deletes them. A part named by
a readable part's ``supersedes`` is ignored by readers (its rows are in the merged part), so a
kill between the merge's rename and the deletions never duplicates an episode.

An episode is identified by its seed. Readers take every readable, non-superseded part; a
corrupt part is reported by name and skipped (never read), so its seeds count as missing and a
resumed collection records them again; the collector moves it aside as ``*.corrupt``.
"""

from __future__ import annotations

import json
import os
import re
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from keto import __version__
from keto.data.schema import Schema, stack_strings
from keto.errors import KetoError
from keto.formats import check_format

FORMAT = "keto-dataset"
#: 2: a task's measurements are columns of their declared dtype and shape, listed in dataset.json
#: and in every part (version 1 stored four fixed scalars, so push's three ``moved`` numbers were NaN)
FORMAT_VERSION = 2
PART_FORMAT = "keto-episodes"
INDEX_FORMAT = "keto-index"
META_NAME = "dataset.json"
INDEX_NAME = "index.json"
LOCK_NAME = ".lock"
SHARDS_DIR = "shards"
SHARD_PATTERN = re.compile(r"^shard-(\d{3,})$")
PART_PATTERN = re.compile(r"^part-(\d{6,})\.h5$")
SEQ_PATTERN = re.compile(r"^part-(\d{6,})\.h5")  # also matches *.tmp and *.corrupt names

_COMPRESSION = {"compression": "gzip", "compression_opts": 4, "shuffle": True, "fletcher32": True}


def warn(message: str) -> None:
    """One warning line on stderr."""
    print(f"keto: warning: {message}", file=sys.stderr, flush=True)


def tool_family(name: str) -> str:
    """``test/hammer/0007`` -> ``hammer``; any tool that is not from a built-in set -> ``user``."""
    from keto.tools.generator import FAMILIES, SPLITS

    parts = str(name).split("/")
    if len(parts) == 3 and parts[0] in SPLITS and parts[1] in FAMILIES and parts[2].isdigit():
        return parts[1]
    return "user"


# --------------------------------------------------------------------------------------- parts

def fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_part(path: Path, rows: Sequence[dict[str, Any]], attrs: dict[str, Any], schema: Schema) -> None:
    """Write ``rows`` (made by :meth:`Schema.row`) as one part at ``path``, atomically
    (temporary name, fsync, rename). The part names its measurements in its attributes."""
    import h5py

    if not rows:
        raise ValueError("a part holds at least one episode")
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    n = len(rows)
    try:
        with h5py.File(tmp, "w", libver="v110") as f:
            for name, (dtype, _) in schema.numeric.items():
                data = np.stack([np.asarray(r[name], dtype=dtype) for r in rows])
                chunks = (1,) + data.shape[1:] if name == "points" else (n,) + data.shape[1:]
                f.create_dataset(name, data=data, chunks=chunks, **_COMPRESSION)
            for name in schema.strings:
                data = stack_strings([r[name] for r in rows])
                f.create_dataset(name, data=data, chunks=data.shape, **_COMPRESSION)
            f.attrs["format"] = PART_FORMAT
            f.attrs["format_version"] = FORMAT_VERSION
            f.attrs["keto_version"] = __version__
            f.attrs["created"] = time.time()
            for key, value in attrs.items():
                f.attrs[key] = json.dumps(value) if isinstance(value, (list, dict)) else value
            f.attrs["measurements"] = json.dumps(schema.to_json())
            f.flush()
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise
    fsync_dir(path.parent)


class CorruptPart(Exception):
    """A part that cannot be read completely and consistently."""


def read_part(path: Path, schema: Schema | None = None, fields: Iterable[str] | None = None,
              check: bool = True) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The columns (strings decoded to ``str`` arrays) and attributes of one part.

    The part's own attributes name its measurements; given ``schema`` (its dataset's), a part
    with other measurements is refused. Every dataset is checked: present, one row per episode,
    the documented shape and dtype, and its checksums (by reading it). Any problem raises
    :class:`CorruptPart` with the reason. ``fields`` limits what is returned; with ``check`` the
    other numeric fields are read too, to check their checksums (structure and shapes are always
    checked).
    """
    import h5py

    try:
        with h5py.File(path, "r") as f:
            attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
            if attrs.get("format") != PART_FORMAT:
                raise CorruptPart(f"not a keto part (format {attrs.get('format')!r})")
            if attrs.get("format_version") != FORMAT_VERSION:
                raise CorruptPart(f"part format version {attrs.get('format_version')!r}, expected {FORMAT_VERSION}")
            try:
                own = Schema.from_json(json.loads(attrs["measurements"]))
            except (KeyError, TypeError, ValueError) as err:
                raise CorruptPart(f"unreadable measurements attribute ({err})") from None
            if schema is not None and own != schema:
                raise CorruptPart(f"it holds the measurements {own.describe()}, its dataset {schema.describe()}")
            attrs["measurements"] = own.to_json()
            wanted = own.fields if fields is None else tuple(fields)
            missing = [name for name in own.fields if name not in f]
            if missing:
                raise CorruptPart(f"missing datasets {', '.join(missing)}")
            n = f["seed"].shape[0] if f["seed"].ndim == 1 else -1
            if n < 1:
                raise CorruptPart("no episodes")
            columns: dict[str, np.ndarray] = {}
            for name in own.fields:
                ds = f[name]
                if ds.shape[:1] != (n,):
                    raise CorruptPart(f"{name} has {ds.shape[:1]} rows, expected {n}")
                if name in own.numeric:
                    dtype, shape = own.numeric[name]
                    if ds.dtype != dtype or len(ds.shape) != 1 + len(shape) or any(
                            want is not None and got != want for want, got in zip(shape, ds.shape[1:], strict=True)):
                        raise CorruptPart(f"{name} is {ds.dtype}{list(ds.shape)}, expected {dtype}{list(shape)}")
                elif ds.dtype.kind != "S" or ds.shape[1:] != own.strings[name]:
                    raise CorruptPart(f"{name} is {ds.dtype}{list(ds.shape)}, expected strings")
                if fields is None or name in wanted:
                    data = ds[()]
                    if name in own.strings:
                        data = np.char.decode(data, "utf-8")
                    columns[name] = data
                elif check and name in own.numeric:
                    ds[()]  # reading checks the chunks' checksums
            seeds = columns.get("seed")
            if seeds is None:
                seeds = f["seed"][()]
            if len(np.unique(seeds)) != n:
                raise CorruptPart("a seed appears twice")
    except CorruptPart:
        raise
    except Exception as err:  # h5py raises OSError, KeyError, ValueError, RuntimeError... on bad files
        raise CorruptPart(f"{type(err).__name__}: {err}".splitlines()[0]) from None
    if "supersedes" in attrs:
        try:
            attrs["supersedes"] = list(json.loads(attrs["supersedes"]))
        except (TypeError, ValueError):
            raise CorruptPart("unreadable supersedes attribute") from None
    else:
        attrs["supersedes"] = []
    return {k: columns[k] for k in wanted if k in columns}, attrs


def next_part_seq(shard_dir: Path) -> int:
    """The next free part number in a shard (counting temporary and moved-aside files)."""
    highest = 0
    if shard_dir.is_dir():
        for entry in os.listdir(shard_dir):
            m = SEQ_PATTERN.match(entry)
            if m:
                highest = max(highest, int(m.group(1)))
    return highest + 1


def part_name(seq: int) -> str:
    return f"part-{seq:06d}.h5"


def shard_name(index: int) -> str:
    return f"shard-{index:03d}"


# --------------------------------------------------------------------------------------- scan

@dataclass
class PartInfo:
    rel: str  # "shard-000/part-000001.h5", relative to DIR/shards
    n: int
    seeds: list[int]
    supersedes: list[str]
    size: int
    mtime_ns: int

    @property
    def shard(self) -> str:
        return self.rel.split("/", 1)[0]


@dataclass
class Scan:
    """What a dataset folder holds, from its parts."""

    root: Path
    schema: Schema  # the dataset's columns, which every live part has
    parts: list[PartInfo] = field(default_factory=list)  # live parts, sorted
    location: dict[int, tuple[str, int]] = field(default_factory=dict)  # seed -> (part rel, row)
    corrupt: list[tuple[str, str]] = field(default_factory=list)  # (part rel, reason)
    moved_aside: list[str] = field(default_factory=list)  # *.corrupt files
    temporary: list[str] = field(default_factory=list)  # *.tmp files
    superseded: list[str] = field(default_factory=list)  # parts whose rows live in a merged part
    duplicates: list[tuple[int, str, str]] = field(default_factory=list)  # (seed, kept, ignored)
    shards: list[str] = field(default_factory=list)

    def seeds(self) -> np.ndarray:
        return np.array(sorted(self.location), dtype=np.int64)


def _list_shards(root: Path) -> list[Path]:
    base = root / SHARDS_DIR
    if not base.is_dir():
        return []
    return sorted(p for p in base.iterdir() if p.is_dir() and SHARD_PATTERN.match(p.name))


def scan(root: Path, schema: Schema, verify: str = "all", report: Callable[[str], None] | None = warn) -> Scan:
    """Read every part of the dataset in ``root``, whose columns are ``schema``.

    ``verify="all"`` reads every part in full (checking every checksum); ``"changed"`` trusts
    the index for parts whose size and modification time are unchanged. Corrupt parts are
    reported through ``report`` and skipped; so is a part of other measurements than ``schema``.
    """
    root = Path(root)
    cached = _read_index(root, schema) if verify == "changed" else {}
    result = Scan(root=root, schema=schema)
    valid: list[PartInfo] = []
    bad: dict[str, str] = {}
    for shard_dir in _list_shards(root):
        result.shards.append(shard_dir.name)
        for entry in sorted(os.listdir(shard_dir)):
            rel = f"{shard_dir.name}/{entry}"
            if entry.endswith(".tmp"):
                result.temporary.append(rel)
                continue
            if ".corrupt" in entry:
                result.moved_aside.append(rel)
                continue
            if not PART_PATTERN.match(entry):
                continue
            path = shard_dir / entry
            try:
                st = path.stat()
            except OSError:
                continue  # gone between listdir and stat (a merge deleting its sources)
            hit = cached.get(rel)
            if hit and hit.get("size") == st.st_size and hit.get("mtime_ns") == st.st_mtime_ns:
                valid.append(PartInfo(rel, int(hit["n"]), [int(s) for s in hit["seeds"]],
                                      list(hit.get("supersedes", [])), st.st_size, st.st_mtime_ns))
                continue
            try:
                columns, attrs = read_part(path, schema, fields=("seed",))
            except CorruptPart as err:
                if path.exists():  # else a running collector's merge just deleted it: not corrupt
                    bad[rel] = str(err)
                continue
            seeds = [int(s) for s in columns["seed"]]
            valid.append(PartInfo(rel, len(seeds), seeds, [str(s) for s in attrs["supersedes"]],
                                  st.st_size, st.st_mtime_ns))
    superseded = {f"{p.shard}/{name}" for p in valid for name in p.supersedes}
    for info in valid:
        if info.rel in superseded:
            result.superseded.append(info.rel)
            continue
        result.parts.append(info)
        for row, seed in enumerate(info.seeds):
            if seed in result.location:
                result.duplicates.append((seed, result.location[seed][0], info.rel))
                continue
            result.location[seed] = (info.rel, row)
    for rel, reason in bad.items():
        if rel in superseded:
            result.superseded.append(rel)
            continue
        result.corrupt.append((rel, reason))
        if report is not None:
            report(f"corrupt part {root / SHARDS_DIR / rel}: {reason}; skipped")
    if report is not None:
        for seed, kept, ignored in result.duplicates:
            report(f"seed {seed} is stored twice ({kept} and {ignored}); using {kept}")
    return result


def repair(scan_result: Scan, report: Callable[[str], None] | None = warn) -> None:
    """What a collector does before writing: move corrupt parts aside (``*.corrupt``, never
    deleted), remove temporary files left by a kill and parts superseded by a merged part."""
    base = scan_result.root / SHARDS_DIR
    for rel, _ in scan_result.corrupt:
        src = base / rel
        dst = src.with_name(src.name + ".corrupt")
        k = 1
        while dst.exists():
            dst = src.with_name(f"{src.name}.corrupt.{k}")
            k += 1
        os.replace(src, dst)
        fsync_dir(src.parent)
        scan_result.moved_aside.append(f"{rel.split('/')[0]}/{dst.name}")
        if report is not None:
            report(f"moved corrupt part aside: {dst}; its episodes will be collected again")
    for rel in scan_result.temporary + scan_result.superseded:
        try:
            (base / rel).unlink()
        except FileNotFoundError:
            pass
    scan_result.corrupt = []
    scan_result.temporary = []
    scan_result.superseded = []


# -------------------------------------------------------------------------------------- index

def _read_index(root: Path, schema: Schema) -> dict[str, dict[str, Any]]:
    try:
        doc = json.loads((root / INDEX_NAME).read_text())
    except (OSError, ValueError):
        return {}
    if not isinstance(doc, dict) or doc.get("format") != INDEX_FORMAT or doc.get("format_version") != FORMAT_VERSION \
            or doc.get("measurements") != schema.to_json() or not isinstance(doc.get("parts"), dict):
        return {}  # the index only vouches for parts checked against these columns
    return doc["parts"]


def write_index(scan_result: Scan) -> None:
    """Write ``index.json`` (atomically): per part its size, time and seeds, and seed -> location.

    It is only a cache: :func:`scan` rebuilds it from the parts whenever they differ from it."""
    doc = {
        "format": INDEX_FORMAT, "format_version": FORMAT_VERSION, "keto_version": __version__,
        "measurements": scan_result.schema.to_json(), "episodes": len(scan_result.location),
        "parts": {p.rel: {"size": p.size, "mtime_ns": p.mtime_ns, "n": p.n, "seeds": p.seeds,
                          "supersedes": p.supersedes} for p in scan_result.parts},
        "seeds": {str(seed): [rel.split("/")[0], rel.split("/")[1], row]
                  for seed, (rel, row) in sorted(scan_result.location.items())},
    }
    write_json_atomic(scan_result.root / INDEX_NAME, doc)


def write_json_atomic(path: Path, doc: Any) -> None:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w") as f:
        f.write(json.dumps(doc, indent=1) + "\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fsync_dir(path.parent)


# ------------------------------------------------------------------------------------ metadata

def read_meta(root: Path) -> dict[str, Any]:
    """``dataset.json``; KetoError if the folder is not a keto dataset of this keto's format."""
    path = Path(root) / META_NAME
    if not path.is_file():
        raise KetoError(f"{root} is not a keto dataset (no {META_NAME})")
    try:
        meta = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise KetoError(f"{path} is unreadable: {err}") from None
    check_format(meta, FORMAT, FORMAT_VERSION, str(path), "keto dataset description")
    meta_schema(meta, path)
    return meta


def meta_schema(meta: dict[str, Any], where: str | os.PathLike[str] = META_NAME) -> Schema:
    """The columns a dataset's ``dataset.json`` declares (written from its task's measurements
    when the dataset was created, so a dataset stays readable when a task's declaration changes)."""
    try:
        return Schema.from_json(meta.get("measurements"))
    except ValueError as err:
        raise KetoError(f"{where}: unreadable measurements ({err})") from None


def new_meta(task: str, **identity: Any) -> dict[str, Any]:
    """The ``dataset.json`` of a new dataset of ``task``: format, task, the task's measurements
    (see :meth:`Schema.for_task`) and ``identity`` (policy, tools, ...)."""
    return {"format": FORMAT, "format_version": FORMAT_VERSION, "task": task,
            "measurements": Schema.for_task(task).to_json(), **identity}


class DirLock:
    """An exclusive ``flock`` on ``<folder>/.lock``; the kernel releases it when the process dies."""

    def __init__(self, folder: Path, what: str, wait_s: float = 0.0) -> None:
        self.path = Path(folder) / LOCK_NAME
        self.what = what
        self.wait_s = wait_s
        self.fd: int | None = None

    def __enter__(self) -> DirLock:
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def acquire(self) -> None:
        try:
            import fcntl
        except ImportError:  # not POSIX: no locking
            return
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        deadline = time.monotonic() + self.wait_s
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except OSError:
                if time.monotonic() >= deadline:
                    os.close(fd)
                    raise KetoError(f"{self.path.parent} is in use by another {self.what}") from None
                time.sleep(0.1)
        self.fd = fd

    def release(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


# ----------------------------------------------------------------------------------- reading

class Dataset:
    """Read access to a collected dataset (see :func:`open_dataset`).

    Episodes are ordered by seed: ``ds[i]`` is the episode with seed ``ds.seeds[i]``.
    """

    def __init__(self, root: Path, verify: str = "changed", report: Callable[[str], None] | None = warn) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise KetoError(f"{self.root} is not a folder")
        self.meta = read_meta(self.root)
        self.schema = meta_schema(self.meta, self.root / META_NAME)
        self.scan = scan(self.root, self.schema, verify=verify, report=report)
        self.seeds = self.scan.seeds()
        self._load = lru_cache(maxsize=16)(self._load_part)

    def __len__(self) -> int:
        return len(self.seeds)

    def __repr__(self) -> str:
        return f"Dataset({str(self.root)!r}, {len(self)} episodes, {self.meta['task']}/{self.meta['policy']})"

    @property
    def corrupt(self) -> list[tuple[str, str]]:
        return list(self.scan.corrupt)

    @property
    def fields(self) -> tuple[str, ...]:
        """Every field an episode of this dataset holds: the fixed ones, then its task's measurements."""
        return self.schema.fields

    @property
    def measurements(self) -> tuple[str, ...]:
        """The names of the task's measurements stored here (see :mod:`keto.data.schema`)."""
        return self.schema.names()

    def _load_part(self, rel: str) -> dict[str, np.ndarray]:
        try:
            columns, _ = read_part(self.root / SHARDS_DIR / rel, self.schema)
        except CorruptPart as err:
            raise KetoError(f"corrupt part {self.root / SHARDS_DIR / rel}: {err}") from None
        return columns

    def __getitem__(self, i: int) -> dict[str, Any]:
        if not isinstance(i, (int, np.integer)):
            raise TypeError(f"dataset indices are integers, got {type(i).__name__}")
        n = len(self.seeds)
        if not -n <= i < n:
            raise IndexError(f"episode index {i} out of range for {n} episodes")
        return self.episode(int(self.seeds[i]))

    def episode(self, seed: int) -> dict[str, Any]:
        """The episode with this seed (every field of :attr:`fields`, and ``family``): arrays for
        array fields, Python scalars for the rest."""
        if seed not in self.scan.location:
            raise KeyError(f"no episode with seed {seed} in {self.root}")
        rel, row = self.scan.location[seed]
        columns = self._load(rel)
        out: dict[str, Any] = {}
        for name in self.fields:
            value = columns[name][row]
            if np.ndim(value) == 0:
                out[name] = value.item()
            else:
                out[name] = np.array(value)
        out["family"] = tool_family(out["tool"])
        return out

    def arrays(self, fields: Iterable[str] | None = None) -> dict[str, np.ndarray]:
        """Every episode's fields (default: all of :attr:`fields`, measurements included) stacked
        along a first axis, sorted by seed (strings as ``str`` arrays); ``family`` (from ``tool``)
        when asked for."""
        wanted = self.fields if fields is None else tuple(fields)
        unknown = [f for f in wanted if f not in self.fields and f != "family"]
        if unknown:
            raise KetoError(f"unknown fields {', '.join(unknown)} (fields: {', '.join(self.fields)})")
        read = tuple(dict.fromkeys(["seed"] + [f for f in wanted if f != "family"] +
                                   (["tool"] if "family" in wanted else [])))
        pieces: dict[str, list[np.ndarray]] = {name: [] for name in read}
        order: list[np.ndarray] = []
        for info in self.scan.parts:
            rows = [row for row, seed in enumerate(info.seeds) if self.scan.location.get(seed) == (info.rel, row)]
            if not rows:
                continue
            path = self.root / SHARDS_DIR / info.rel
            try:
                columns = (read_part(path, self.schema, fields=read, check=False)[0] if fields is not None
                           else self._load(info.rel))
            except CorruptPart as err:
                raise KetoError(f"corrupt part {path}: {err}") from None
            for name in read:
                pieces[name].append(columns[name][rows])
            order.append(columns["seed"][rows])
        if not order:
            numeric, strings = self.schema.numeric, self.schema.strings
            return {name: (np.zeros((0,) + tuple(d or 0 for d in numeric[name][1]), numeric[name][0])
                           if name in numeric else np.zeros((0,) + strings.get(name, ()), dtype=str)) for name in wanted}
        sort = np.argsort(np.concatenate(order), kind="stable")
        out: dict[str, np.ndarray] = {}
        for name in read:
            try:
                stacked = np.concatenate(pieces[name])
            except ValueError:
                shapes = sorted({p.shape[1:] for p in pieces[name]})
                raise KetoError(f"{name} has different shapes across parts: {shapes}") from None
            out[name] = stacked[sort]
        if "family" in wanted:
            out["family"] = np.array([tool_family(t) for t in out["tool"]], dtype=str)
        return {name: out[name] for name in wanted}

    def info(self) -> dict[str, Any]:
        """Counts and rates: overall, per tool family, grasp rate, failure reasons, storage."""
        cols = self.arrays(("success", "grasped", "failure", "tool", "family"))
        n = len(self)
        families: dict[str, dict[str, Any]] = {}
        for fam in sorted(set(cols["family"].tolist())) if n else []:
            mask = cols["family"] == fam
            k = int(mask.sum())
            s = int(cols["success"][mask].sum())
            families[fam] = {"episodes": k, "successes": s, "success_rate": s / k}
        failures: dict[str, int] = {}
        for reason in cols["failure"].tolist() if n else []:
            if reason:
                failures[reason] = failures.get(reason, 0) + 1
        successes = int(cols["success"].sum()) if n else 0
        grasped = int(cols["grasped"].sum()) if n else 0
        size = 0
        for dirpath, _, files in os.walk(self.root):
            for name in files:
                try:
                    size += os.stat(os.path.join(dirpath, name)).st_size
                except OSError:
                    pass
        return {
            "path": str(self.root), "task": self.meta["task"], "policy": self.meta["policy"],
            "policy_version": self.meta.get("policy_version"), "tools": self.meta["tools"],
            "layout": self.meta.get("layout"), "keto_version": self.meta.get("keto_version"),
            "measurements": self.schema.to_json(),
            "episodes": n, "successes": successes, "success_rate": successes / n if n else 0.0,
            "grasped": grasped, "grasp_success_rate": grasped / n if n else 0.0,
            "families": families, "failures": dict(sorted(failures.items())),
            "seed_min": int(self.seeds[0]) if n else None, "seed_max": int(self.seeds[-1]) if n else None,
            "shards": len(self.scan.shards), "parts": len(self.scan.parts), "size_bytes": size,
            "corrupt_parts": [{"part": rel, "reason": reason} for rel, reason in self.scan.corrupt],
            "moved_aside": list(self.scan.moved_aside), "duplicates": len(self.scan.duplicates),
        }


def open_dataset(root: str | os.PathLike[str], verify: str = "changed") -> Dataset:
    """Open the dataset in folder ``root`` for reading: ``len(ds)``, ``ds.seeds``, ``ds[i]``,
    ``ds.episode(seed)``, ``ds.arrays()`` and ``ds.info()``. Corrupt parts are reported on stderr
    and skipped. ``verify="all"`` re-reads every part instead of trusting ``index.json``."""
    if verify not in ("all", "changed"):
        raise ValueError(f"verify must be 'all' or 'changed', got {verify!r}")
    return Dataset(Path(root), verify=verify)


def stack_arrays(folders: Sequence[str | os.PathLike[str]], fields: Sequence[str]) -> tuple[dict[str, np.ndarray], list[int]]:
    """``fields`` of every episode of the dataset ``folders``, concatenated in folder order, and
    how many episodes each folder gave: what every learner reads its trials with. A folder that
    is not a dataset, or no episode at all, is a one-line :class:`KetoError`."""
    parts: dict[str, list[np.ndarray]] = {name: [] for name in fields}
    episodes = []
    for folder in folders:
        if not (Path(folder) / META_NAME).is_file():
            raise KetoError(f"{folder} is not a keto dataset folder (no {META_NAME})")
        arrays = open_dataset(folder).arrays(tuple(fields))
        episodes.append(len(arrays[fields[0]]))
        for name in fields:
            parts[name].append(arrays[name])
    if not any(episodes):
        raise KetoError(f"no trials in {', '.join(map(str, folders)) or 'no folders'}")
    return {name: np.concatenate(parts[name]) for name in fields}, episodes


def format_info(info: dict[str, Any]) -> str:
    """The ``keto dataset info`` text."""
    n = info["episodes"]
    lines = [
        f"{info['path']}: {info['task']} / {info['policy']} (v{info['policy_version']}) / {info['tools']}"
        f" ({info['layout']} layout, keto {info['keto_version']})",
        f"episodes: {n}" + (f" (seeds {info['seed_min']}-{info['seed_max']})" if n else ""),
        f"success: {info['successes']}/{n} = {100 * info['success_rate']:.1f}%",
        f"grasp success: {info['grasped']}/{n} = {100 * info['grasp_success_rate']:.1f}%",
    ]
    for fam, d in info["families"].items():
        lines.append(f"  family {fam}: {d['successes']}/{d['episodes']} = {100 * d['success_rate']:.1f}%")
    failures = ", ".join(f"{k} {v}" for k, v in info["failures"].items()) or "none"
    lines.append(f"failures: {failures}")
    lines.append(f"measurements: {Schema.from_json(info['measurements']).describe()}")
    lines.append(f"storage: {info['shards']} shards, {info['parts']} parts, {_human(info['size_bytes'])} on disk")
    if info["corrupt_parts"]:
        lines.append(f"corrupt parts ({len(info['corrupt_parts'])}, skipped): " +
                     ", ".join(f"{c['part']} ({c['reason']})" for c in info["corrupt_parts"]))
    else:
        lines.append("corrupt parts: none")
    if info["moved_aside"]:
        lines.append(f"moved aside earlier: {', '.join(info['moved_aside'])}")
    if info["duplicates"]:
        lines.append(f"duplicate seeds ignored: {info['duplicates']}")
    return "\n".join(lines)


def _human(size: int) -> str:
    value = float(size)
    for unit in ("B", "KiB", "MiB", "GiB"):
        if value < 1024 or unit == "GiB":
            return f"{value:.0f} {unit}" if unit == "B" else f"{value:.1f} {unit}"
        value /= 1024
    return f"{size} B"
