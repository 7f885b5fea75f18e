"""The models shipped with keto, one folder per task (see RESULTS.md for how they were trained and
what they reach): the keypoint generator in ``TASK/``, other learned methods' models in
``TASK/METHOD/``."""

from __future__ import annotations

from pathlib import Path

from keto.errors import KetoError

HERE = Path(__file__).parent


def default_checkpoint(task: str, method: str = "keto") -> Path:
    """The shipped checkpoint folder of ``method`` for ``task``: ``TASK/`` for keto, ``TASK/METHOD/``
    for another learned method (End-to-End: ``TASK/end-to-end/``)."""
    def folder_of(t: str) -> Path:
        return HERE / t if method == "keto" else HERE / t / method

    folder = folder_of(task)
    if not (folder / "model.safetensors").is_file():
        shipped = sorted(p.name for p in HERE.iterdir() if (folder_of(p.name) / "model.safetensors").is_file())
        raise KetoError(f"no shipped {method} model for task {task!r} (shipped for: {', '.join(shipped) or 'none'}); "
                        "pass --checkpoint")
    return folder
