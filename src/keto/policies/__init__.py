"""Policies: noop, random, the handcrafted heuristic and the privileged oracle."""

from __future__ import annotations

from keto.errors import KetoError
from keto.policies.base import KeypointPolicy, Policy
from keto.policies.heuristic import HeuristicPolicy
from keto.policies.noop import NoopPolicy
from keto.policies.oracle import OraclePolicy
from keto.policies.random import RandomPolicy

POLICIES = ("noop", "random", "heuristic", "oracle", "keto", "template", "end-to-end")


def make_policy(name: str, task: str, checkpoint: str | None = None, explore: float = 0.0) -> Policy:
    """A policy by name for a task.

    ``keto`` loads ``checkpoint`` (default: the shipped model); ``template`` needs one: a saved
    template library (``.npz``) or a folder of collected datasets.
    """
    if name == "noop":
        return NoopPolicy()
    if name == "random":
        return RandomPolicy()
    if name == "heuristic":
        return HeuristicPolicy(task)
    if name == "oracle":
        return OraclePolicy(task)
    if name == "keto":
        from keto.checkpoints import default_checkpoint
        from keto.policies.learned import KetoPolicy

        return KetoPolicy(task, checkpoint or default_checkpoint(task), explore=explore)
    if name == "template":
        from keto.policies.template import TemplatePolicy

        if checkpoint is None:
            raise KetoError("the template policy needs a library: --checkpoint LIBRARY.npz or a dataset folder")
        return TemplatePolicy(task, checkpoint)
    if name == "end-to-end":
        from keto.policies.end_to_end import EndToEndPolicy

        if checkpoint is None:
            raise KetoError("the end-to-end policy needs a model: --checkpoint FOLDER (from keto train --model end-to-end)")
        return EndToEndPolicy(task, checkpoint, explore=explore)
    raise KetoError(f"unknown policy {name!r} (expected one of {', '.join(POLICIES)})")


__all__ = ["POLICIES", "HeuristicPolicy", "KeypointPolicy", "NoopPolicy", "OraclePolicy", "Policy", "RandomPolicy", "make_policy"]
