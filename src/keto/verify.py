"""``keto benchmark --verify K OUT``: replay episodes of a benchmark folder and compare.

Every episode is a deterministic function of its cell's settings and checkpoint, so replaying
a stored episode must give its stored record again, field for field (the wall-clock fields
aside). For every cell of ``OUT/cells`` this replays K episodes chosen by a seeded generator
(the seed is printed, so anyone can replay the same ones) with OUT's checkpoints and stops at
the first difference.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from keto.errors import KetoError

#: record fields that measure the machine, not the episode
WALL_CLOCK = ("seconds", "timings")


def _cells(out: Path) -> list[tuple[Path, dict[str, Any]]]:
    if not out.is_dir():
        raise KetoError(f"{out} is not a benchmark folder")
    found = []
    for path in sorted((out / "cells").glob("*/*.json")):
        try:
            saved = json.loads(path.read_text())
        except ValueError as err:
            raise KetoError(f"{path} is not a cell result ({err})") from None
        if isinstance(saved, dict) and saved.get("records"):
            found.append((path, saved))
    if not found:
        raise KetoError(f"{out} holds no benchmark records (no OUT/cells/TASK/*.json with episodes)")
    return found


def _checkpoint(out: Path, path: Path, saved: dict[str, Any]) -> str | None:
    """The checkpoint of a cell inside OUT (a moved folder keeps working), or None for a
    method without one; KetoError when the cell names one that is missing."""
    rel = saved.get("checkpoint_rel")
    absolute = saved.get("config", {}).get("checkpoint")
    if rel is None and absolute is None:
        return None
    candidate = out / rel if rel is not None else Path(absolute)
    if not candidate.exists():
        raise KetoError(f"checkpoint {candidate} of cell {path.relative_to(out)} is missing")
    return str(candidate)


def _plain(record: dict[str, Any]) -> dict[str, Any]:
    from keto.evaluation import _plain as plain

    # through JSON, as the stored record went: tuples become lists, NaN stays NaN
    return json.loads(json.dumps({k: v for k, v in record.items() if k not in WALL_CLOCK}, default=plain))


def _same(a: Any, b: Any) -> bool:
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def verify(out: Path, k: int, seed: int = 0, log: Any = print) -> int:
    """Replay ``k`` episodes of every cell of ``out``; 0 when every replay matched, 1 at the
    first difference (one line naming cell, episode and field). A folder without records or a
    missing checkpoint is a KetoError (the CLI exits 2)."""
    from keto.evaluation import EvalConfig, Runner
    from keto.provenance import digest_path

    if k < 1:
        raise KetoError(f"--verify needs K >= 1, got {k}")
    out = Path(out)
    cells = _cells(out)
    checkpoints = [_checkpoint(out, path, saved) for path, saved in cells]  # every missing one before any replay
    rng = np.random.default_rng(seed)
    log(f"verify: {k} episode(s) per cell of {len(cells)} cells, chosen with seed {seed}")
    for (path, saved), checkpoint in zip(cells, checkpoints, strict=True):
        name = path.relative_to(out / "cells").with_suffix("").as_posix()
        stored_digest = saved.get("checkpoint_digest")
        if checkpoint is not None and stored_digest is not None and digest_path(checkpoint) != stored_digest:
            log(f"{name}: the checkpoint {checkpoint} differs from the one the cell evaluated (field checkpoint)")
            return 1
        records = saved["records"]
        chosen = sorted(int(i) for i in rng.choice(len(records), size=min(k, len(records)), replace=False))
        fields = {f: v for f, v in saved["config"].items() if f in EvalConfig.__dataclass_fields__}
        config = EvalConfig(**{**fields, "checkpoint": checkpoint, "workers": 1})
        runner = Runner(config)
        for i in chosen:
            stored = _plain(records[i])
            replayed = _plain(runner.episode(int(stored.get("episode", i))))
            for field in sorted(set(stored) | set(replayed)):
                if not _same(stored.get(field), replayed.get(field)):
                    log(f"{name}: episode {stored.get('episode', i)} differs in field {field!r}: stored "
                        f"{json.dumps(stored.get(field))[:80]}, replayed {json.dumps(replayed.get(field))[:80]}")
                    return 1
        log(f"{name}: episodes {', '.join(map(str, chosen))} replayed identically")
    return 0
