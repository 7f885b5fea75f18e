"""The method interface: what the CLI, evaluation, collection, the self-supervised loop, the
benchmark, rendering and the report know about a method.

A method is a way to act on a tool (a policy) and, for the learned ones, a way to fit that
policy to trials. Everything else in keto reads methods from one registry
(:mod:`keto.methods`), so adding a method is one file and one registry line.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # policies import torch lazily; the interface must stay cheap to import
    from keto.policies.base import Policy


@dataclass(frozen=True)
class Budget:
    """How much fitting one round gets; every learned method of a round gets the same budget.

    Args:
        iterations: the gradient steps a network has taken when the fit ends, counted from its
            first fit: a fit warm-started from a checkpoint of ``k`` steps adds
            ``iterations - k`` (the self-supervised loop's schedule). Methods without networks
            ignore it.
        seed: seed of the fit (network initialisation, batch order).
        warm_start: the checkpoint of the previous round, to continue from (None: from scratch).
    """

    iterations: int
    seed: int = 0
    warm_start: str | None = None


class Method(ABC):
    """One method of the benchmark.

    Class attributes:
        name: the registry key and the CLI's ``--policy``/``--methods`` value (no commas or spaces).
        label: how tables and plots name it.
        colour: its matplotlib colour in plots.
        trains: whether it learns from trials (it then implements :meth:`fit` and
            :meth:`is_current`, and its policy loads a checkpoint: ``--checkpoint``).
        keypoints: whether its policy is a keypoint policy (it can be drawn as keypoints).
        privileged: whether it reads ground truth a real robot lacks (the oracle).
        uses_fit_of: the method whose fit this one's policy loads, when it has none of its own
            (``end-to-end-raw`` executes ``end-to-end``'s model differently). A loop that fits
            methods fits that one once and hands its checkpoint to both; this method's own
            :meth:`fit` and :meth:`is_current` then just delegate.
    """

    name: str = ""
    label: str = ""
    colour: str = "0.5"
    trains: bool = False
    keypoints: bool = False
    privileged: bool = False
    uses_fit_of: str | None = None

    @abstractmethod
    def policy(self, task: str, checkpoint: str | None = None, explore: float = 0.0) -> Policy:
        """The policy for ``task``; learned methods load ``checkpoint`` (None: the shipped one,
        or a one-line :class:`~keto.errors.KetoError` when there is none). ``explore`` is the
        probability of acting on a lower-ranked candidate while collecting trials."""

    def fit(self, task: str, folders: list[Path], out: Path, budget: Budget, progress: bool = True) -> Path:
        """Fit the method to the trials in dataset ``folders``; write the fit into the folder
        ``out`` (this method's own: it is created, and an interrupted fit there is resumed) and
        return the checkpoint path :meth:`policy` loads (:meth:`checkpoint_of` ``out``)."""
        raise NotImplementedError(f"{self.name} does not learn from trials")

    def is_current(self, task: str, folders: list[Path], out: Path, budget: Budget) -> bool:
        """Whether ``out`` already holds this method fitted to exactly these trials with at least
        this budget (a resumed run then reuses it)."""
        return False

    def checkpoint_of(self, out: Path) -> Path:
        """The path :meth:`policy` loads for a fit written to ``out``."""
        return Path(out)

    def __repr__(self) -> str:
        return f"<method {self.name}>"
