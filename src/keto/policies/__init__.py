"""Policies: noop, random and the privileged oracle (more arrive with the learned models)."""

from __future__ import annotations

from keto.errors import KetoError
from keto.policies.base import KeypointPolicy, Policy
from keto.policies.noop import NoopPolicy
from keto.policies.oracle import OraclePolicy
from keto.policies.random import RandomPolicy

POLICIES = ("noop", "random", "oracle")


def make_policy(name: str, task: str) -> Policy:
    """A policy by name for a task."""
    if name == "noop":
        return NoopPolicy()
    if name == "random":
        return RandomPolicy()
    if name == "oracle":
        return OraclePolicy(task)
    raise KetoError(f"unknown policy {name!r} (expected one of {', '.join(POLICIES)})")


__all__ = ["POLICIES", "KeypointPolicy", "NoopPolicy", "OraclePolicy", "Policy", "RandomPolicy", "make_policy"]
