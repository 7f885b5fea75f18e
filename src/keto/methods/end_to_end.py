"""End-to-End: the action decoded straight from the cloud (the paper's TOG-Net-style baseline),
with its grasp snapped to the nearest antipodal candidate like every other method's
(:mod:`keto.policies.end_to_end` explains the snap and how the final pose follows it)."""

from __future__ import annotations

from pathlib import Path

from keto.methods.base import Budget, Method
from keto.methods.networks import fit_pair, pair_current


class EndToEnd(Method):
    name = "end-to-end"
    label = "End-to-End"
    colour = "tab:orange"
    trains = True
    #: execute the grasp candidate nearest the decoded grasp (False: the decoded grasp itself)
    snap_grasp = True

    def policy(self, task: str, checkpoint: str | None = None, explore: float = 0.0):
        from keto.checkpoints import default_checkpoint
        from keto.policies.end_to_end import EndToEndPolicy

        return EndToEndPolicy(task, checkpoint or default_checkpoint(task, "end-to-end"), explore=explore,
                              snap_grasp=self.snap_grasp)

    def fit(self, task: str, folders: list[Path], out: Path, budget: Budget, progress: bool = True) -> Path:
        from keto.models.action_net import ActionTrainer, load_action_trials

        return fit_pair(ActionTrainer, task, load_action_trials(folders), folders, out, budget, progress)

    def is_current(self, task: str, folders: list[Path], out: Path, budget: Budget) -> bool:
        from keto.models.action_net import load_action_trials

        if not (Path(out) / "config.json").is_file():
            return False
        return pair_current(out, load_action_trials(folders).digest, budget)
