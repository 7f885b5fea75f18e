"""No-op: the gripper closes in empty air (the floor every method must clear)."""

from __future__ import annotations

from keto.methods.base import Method


class Noop(Method):
    name = "noop"
    label = "No-op"
    colour = "0.9"

    def policy(self, task: str, checkpoint: str | None = None, explore: float = 0.0):
        from keto.policies.noop import NoopPolicy

        return NoopPolicy()
