"""Heuristic: handcrafted keypoints from the cloud's shape (and round 0 of every learning loop)."""

from __future__ import annotations

from keto.methods.base import Method


class Heuristic(Method):
    name = "heuristic"
    label = "Heuristic"
    colour = "tab:gray"
    keypoints = True

    def policy(self, task: str, checkpoint: str | None = None, explore: float = 0.0):
        from keto.policies.heuristic import HeuristicPolicy

        return HeuristicPolicy(task)
