"""The keypoint generators shipped with keto, one folder per task (see RESULTS.md for how they
were trained and what they reach)."""

from __future__ import annotations

from pathlib import Path

from keto.errors import KetoError

HERE = Path(__file__).parent


def default_checkpoint(task: str) -> Path:
    """The shipped checkpoint folder for ``task``."""
    folder = HERE / task
    if not (folder / "model.safetensors").is_file():
        shipped = sorted(p.name for p in HERE.iterdir() if (p / "model.safetensors").is_file())
        raise KetoError(f"no shipped keto model for task {task!r} (shipped: {', '.join(shipped) or 'none'}); "
                        "pass --checkpoint")
    return folder
