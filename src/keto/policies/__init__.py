"""Policies: what acts on one observation. Which policy a method name gives is the method
registry's business: :func:`keto.methods.make_policy`."""

from __future__ import annotations

from keto.policies.base import KeypointPolicy, Policy
from keto.policies.heuristic import HeuristicPolicy
from keto.policies.noop import NoopPolicy
from keto.policies.oracle import OraclePolicy
from keto.policies.random import RandomPolicy

__all__ = ["HeuristicPolicy", "KeypointPolicy", "NoopPolicy", "OraclePolicy", "Policy", "RandomPolicy"]
