"""Policies: noop, random, the handcrafted heuristic and the privileged oracle."""

from __future__ import annotations

from keto.errors import KetoError
from keto.policies.base import KeypointPolicy, Policy
from keto.policies.heuristic import HeuristicPolicy
from keto.policies.noop import NoopPolicy
from keto.policies.oracle import OraclePolicy
from keto.policies.random import RandomPolicy

POLICIES = ("noop", "random", "heuristic", "oracle")


def make_policy(name: str, task: str) -> Policy:
    """A policy by name for a task."""
    if name == "noop":
        return NoopPolicy()
    if name == "random":
        return RandomPolicy()
    if name == "heuristic":
        return HeuristicPolicy(task)
    if name == "oracle":
        return OraclePolicy(task)
    raise KetoError(f"unknown policy {name!r} (expected one of {', '.join(POLICIES)})")


__all__ = ["POLICIES", "HeuristicPolicy", "KeypointPolicy", "NoopPolicy", "OraclePolicy", "Policy", "RandomPolicy", "make_policy"]
