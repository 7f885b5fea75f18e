"""Oracle: keypoints from the tool's true parts (ground truth a real robot lacks: an upper bound)."""

from __future__ import annotations

from keto.methods.base import Method


class Oracle(Method):
    name = "oracle"
    label = "Oracle"
    colour = "0.75"
    keypoints = True
    privileged = True

    def policy(self, task: str, checkpoint: str | None = None, explore: float = 0.0):
        from keto.policies.oracle import OraclePolicy

        return OraclePolicy(task)
