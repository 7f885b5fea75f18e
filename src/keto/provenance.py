"""Where a number came from: content digests of checkpoints and settings, and the machine, code
and command of a run.

A benchmark cell records the digest of the checkpoint it evaluated and of its settings; a cell
file whose digests do not match the current ones is run again rather than reused, so no result
is ever carried over from another model.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import subprocess
import time
from importlib import metadata
from pathlib import Path
from typing import Any


class StageTimes:
    """Seconds per stage that a resumable run actually spent, kept in a JSON file across its
    invocations (a reused stage adds nothing: only work done is timed, never taken from file
    dates)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.seconds: dict[str, float] = json.loads(self.path.read_text()) if self.path.exists() else {}

    @property
    def total(self) -> float:
        return float(sum(self.seconds.values()))

    def add(self, key: str, seconds: float) -> None:
        """Add ``seconds`` under ``key`` and write the file atomically."""
        self.seconds[key] = self.seconds.get(key, 0.0) + seconds
        tmp = self.path.with_name(self.path.name + ".tmp")
        tmp.write_text(json.dumps(self.seconds, indent=2, sort_keys=True) + "\n")
        os.replace(tmp, self.path)

    def __call__(self, key: str, fn: Any) -> Any:
        """Run ``fn`` and add the time it took under ``key``."""
        start = time.perf_counter()
        value = fn()
        self.add(key, time.perf_counter() - start)
        return value


#: the packages whose versions decide the numbers
PACKAGES = ("numpy", "scipy", "torch", "pybullet", "gymnasium", "clarabel", "trimesh", "h5py", "safetensors")


def digest_path(path: str | Path | None) -> str | None:
    """SHA-256 of a file's bytes, or of every file under a folder (relative names and bytes, in
    sorted order; temporary ``*.tmp`` files and lock files left out). None for None; a missing
    path has no digest either."""
    if path is None:
        return None
    path = Path(path)
    h = hashlib.sha256()
    if path.is_file():
        h.update(path.read_bytes())
        return h.hexdigest()
    if not path.is_dir():
        return None
    for file in sorted(p for p in path.rglob("*") if p.is_file()):
        if file.name.endswith(".tmp") or file.name.endswith(".lock"):
            continue
        h.update(file.relative_to(path).as_posix().encode() + b"\0")
        h.update(hashlib.sha256(file.read_bytes()).digest())
    return h.hexdigest()


def digest_json(value: Any) -> str:
    """SHA-256 of a JSON value written canonically (sorted keys)."""
    return hashlib.sha256(json.dumps(value, sort_keys=True, default=str).encode()).hexdigest()


def git_state(root: Path | None = None) -> dict[str, Any]:
    """The commit of the source tree keto runs from and whether it had uncommitted changes
    (``None`` fields when keto does not run from a git checkout)."""
    root = Path(root) if root is not None else Path(__file__).resolve().parents[2]

    def git(*args: str) -> str | None:
        try:
            done = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=20)
        except (OSError, subprocess.SubprocessError):
            return None
        return done.stdout.strip() if done.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    if commit is None:
        return {"commit": None, "dirty": None}
    status = git("status", "--porcelain", "--untracked-files=no")
    return {"commit": commit, "dirty": None if status is None else bool(status)}


def cpu_model() -> str:
    """The CPU's model name (from /proc/cpuinfo where there is one)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def usable_cores() -> int:
    """Cores this process may run on (the affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def versions() -> dict[str, str]:
    """keto's, Python's and the numerical packages' versions."""
    from keto import __version__

    out = {"keto": __version__, "python": platform.python_version(), "platform": platform.platform()}
    for package in PACKAGES:
        try:
            out[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            out[package] = "not installed"
    return out


def machine() -> dict[str, Any]:
    """The machine a run used: CPU model, cores it could use, cores the machine has."""
    return {"cpu": cpu_model(), "cores": usable_cores(), "cpu_count": os.cpu_count()}
