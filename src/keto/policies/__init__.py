"""Policies: what acts on one observation. Which policy a method name gives is the method
registry's business (:mod:`keto.methods`); :func:`make_policy` asks it."""

from __future__ import annotations

from keto.policies.base import KeypointPolicy, Policy
from keto.policies.heuristic import HeuristicPolicy
from keto.policies.noop import NoopPolicy
from keto.policies.oracle import OraclePolicy
from keto.policies.random import RandomPolicy


def make_policy(name: str, task: str, checkpoint: str | None = None, explore: float = 0.0) -> Policy:
    """The policy of method ``name`` for a task (:meth:`keto.methods.base.Method.policy`): learned
    methods load ``checkpoint`` (default: the shipped model, where one ships)."""
    from keto.methods import get_method

    return get_method(name).policy(task, checkpoint, explore)


def __getattr__(name: str):
    if name == "POLICIES":  # read when asked: plug-in methods may be registered after import
        from keto.methods import method_names

        return method_names()
    raise AttributeError(f"module 'keto.policies' has no attribute {name!r}")


__all__ = ["HeuristicPolicy", "KeypointPolicy", "NoopPolicy", "OraclePolicy", "Policy", "RandomPolicy", "make_policy"]
