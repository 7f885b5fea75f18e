"""Where keto keeps files it can always rebuild (part meshes, convex decompositions)."""

from __future__ import annotations

import os
from pathlib import Path


def cache_dir(kind: str) -> Path:
    """``$KETO_CACHE_DIR/<kind>`` (default ``~/.cache/keto/<kind>``), created on demand."""
    root = Path(os.environ.get("KETO_CACHE_DIR") or Path.home() / ".cache" / "keto")
    path = root / kind
    path.mkdir(parents=True, exist_ok=True)
    return path
