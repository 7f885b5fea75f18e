"""What the two network methods (KETO and End-to-End) share: fitting a CVAE + evaluator pair to
trials with the same recipe and budget, resuming an interrupted fit, and telling a current fit.

Both train with :class:`keto.training.Trainer`'s recipe (End-to-End through its subclass
:class:`keto.models.action_net.ActionTrainer`) and the default :class:`~keto.training.TrainConfig`
for the budget's iterations and seed, so "the same budget" means the same schedule, batch and
learning rate for both networks.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from keto.errors import KetoError
from keto.methods.base import Budget


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def fit_pair(trainer_class: type, task: str, data: Any, folders: list[Path], out: Path, budget: Budget,
             progress: bool) -> Path:
    """Train ``trainer_class`` on ``data`` (the trials of ``folders``) into ``out`` until the model
    has taken ``budget.iterations`` steps.

    An interrupted (or shorter) fit of the same trials, settings and warm start in ``out`` is
    resumed (bit for bit the straight run); otherwise the fit starts from ``budget.warm_start`` (its weights and step
    count) or from scratch, and replaces whatever ``out`` held.
    """
    from keto.training import TrainConfig

    out = Path(out)
    config = TrainConfig(task=task, iterations=budget.iterations, seed=budget.seed)
    meta = {"trials": len(data), "data": [str(f) for f in folders], "warm_start": budget.warm_start}
    trainer = trainer_class(config, data, out, meta=meta)
    state = _read_json(out / "train_state.json")
    saved = _read_json(out / "config.json") or {}
    resume = state is not None and state.get("data_hash") == data.digest and \
        _same_settings(state.get("config", {}), config.to_dict()) and saved.get("warm_start") == budget.warm_start
    if not resume and budget.warm_start is not None:
        trainer.warm_start(Path(budget.warm_start))
        if trainer.iteration >= budget.iterations:
            raise KetoError(f"the warm start {budget.warm_start} has taken {trainer.iteration} steps already; "
                            f"a budget of {budget.iterations} adds none")
    trainer.run(progress=progress, resume=resume)
    return out


def _same_settings(saved: dict[str, Any], wanted: dict[str, Any]) -> bool:
    """Training settings equal but for the step count (a longer budget continues a shorter fit)."""
    strip = lambda d: {k: v for k, v in d.items() if k != "iterations"}  # noqa: E731
    return strip(saved) == strip(wanted)


def pair_current(out: Path, digest: str, budget: Budget) -> bool:
    """Whether ``out`` holds a model trained on the trials with hash ``digest``, with the budget's
    seed, for at least the budget's steps."""
    out = Path(out)
    saved = _read_json(out / "config.json")
    if saved is None or not (out / "model.safetensors").is_file():
        return False
    return (saved.get("data_hash") == digest and saved.get("iterations_done", 0) >= budget.iterations
            and saved.get("training", {}).get("seed") == budget.seed)
