"""Random: a random grasp on the cloud and a random final pose near the target."""

from __future__ import annotations

from keto.methods.base import Method


class Random(Method):
    name = "random"
    label = "Random"
    colour = "0.6"

    def policy(self, task: str, checkpoint: str | None = None, explore: float = 0.0):
        from keto.policies.random import RandomPolicy

        return RandomPolicy()
