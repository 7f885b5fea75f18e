"""KETO: keypoints from the learned generator (CVAE proposals ranked by the evaluator), executed
by the shared keypoint -> grasp candidate -> QP path."""

from __future__ import annotations

from pathlib import Path

from keto.methods.base import Budget, Method
from keto.methods.networks import fit_pair, pair_current


class Keto(Method):
    name = "keto"
    label = "KETO"
    colour = "tab:blue"
    trains = True
    keypoints = True

    def policy(self, task: str, checkpoint: str | None = None, explore: float = 0.0):
        from keto.checkpoints import default_checkpoint
        from keto.policies.learned import KetoPolicy

        return KetoPolicy(task, checkpoint or default_checkpoint(task), explore=explore)

    def fit(self, task: str, folders: list[Path], out: Path, budget: Budget, progress: bool = True) -> Path:
        from keto.training import Trainer, load_trials

        return fit_pair(Trainer, task, load_trials(folders), folders, out, budget, progress)

    def is_current(self, task: str, folders: list[Path], out: Path, budget: Budget) -> bool:
        from keto.training import load_trials

        if not (Path(out) / "config.json").is_file():
            return False  # no model: no need to read the trials
        return pair_current(out, load_trials(folders).digest, budget)
