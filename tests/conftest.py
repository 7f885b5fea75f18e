"""Shared fixtures."""

import os
import sys

import pytest


@pytest.fixture(scope="module", autouse=True)
def isolated_cache(tmp_path_factory):
    """Keep keto's rebuildable files (part meshes, decompositions) out of the user's home.

    Set in the environment, so worker processes and subprocesses inherit it.
    """
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("KETO_CACHE_DIR", str(tmp_path_factory.mktemp("keto-cache")))
        yield


def one_error_line(capsys) -> str:
    """stderr holds exactly one line, ``keto: error: ...``, and no traceback."""
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("keto: error: "), err
    assert "Traceback" not in err
    return lines[0]


#: a plug-in module outside keto: two toy methods, registered only through KETO_METHODS
TOY_MODULE = '''"""Toy plug-in methods for keto's tests."""

import json
from pathlib import Path

import numpy as np

from keto.errors import KetoError
from keto.methods.base import Method
from keto.policies.base import Policy
from keto.policies.heuristic import HeuristicPolicy


class ToyPolicy(Policy):
    name = "toy"

    def act(self, obs, rng, privileged=None):
        return np.full(7, np.nan)  # recorded as invalid_action, which no built-in policy produces


class Toy(Method):
    name = "toy"
    label = "Toy"
    colour = "tab:purple"

    def policy(self, task, checkpoint=None, explore=0.0):
        return ToyPolicy()


class ToyLearnedPolicy(HeuristicPolicy):
    name = "toy-learned"


class ToyLearned(Method):
    """Fits like a learned method (its checkpoint counts the trials it saw) and acts like the heuristic."""

    name = "toy-learned"
    label = "Toy (learned)"
    colour = "tab:pink"
    trains = True
    keypoints = True

    def policy(self, task, checkpoint=None, explore=0.0):
        if checkpoint is None:
            raise KetoError("toy-learned needs a checkpoint")
        fit = json.loads(Path(checkpoint).read_text())
        if fit["task"] != task:
            raise KetoError(f"toy-learned checkpoint {checkpoint} is for {fit['task']}, not {task}")
        policy = ToyLearnedPolicy(task)
        policy.version = str(fit["trials"])
        return policy

    def checkpoint_of(self, out):
        return Path(out) / "toy.json"

    def _fit(self, task, folders, budget):
        from keto.data.store import open_dataset

        return {"task": task, "trials": sum(len(open_dataset(f)) for f in folders), "iterations": budget.iterations,
                "warm_start": budget.warm_start}

    def fit(self, task, folders, out, budget, progress=True):
        path = self.checkpoint_of(out)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self._fit(task, folders, budget)))
        return path

    def is_current(self, task, folders, out, budget):
        path = self.checkpoint_of(out)
        return path.is_file() and json.loads(path.read_text()) == self._fit(task, folders, budget)
'''


@pytest.fixture
def toy_methods(tmp_path, monkeypatch):
    """Registers the plug-in methods ``toy`` (acts with a NaN action: every episode fails as
    ``invalid_action``) and ``toy-learned`` (trains: its checkpoint ``OUT/toy.json`` counts the
    trials; acts like the heuristic) from a module written under ``tmp_path``, through
    ``KETO_METHODS`` and ``PYTHONPATH`` only, so spawned workers and subprocesses know them too.
    Returns their names."""
    folder = tmp_path / "plugins"
    folder.mkdir()
    (folder / "keto_toy_methods.py").write_text(TOY_MODULE)
    monkeypatch.syspath_prepend(str(folder))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(p for p in (str(folder), os.environ.get("PYTHONPATH")) if p))
    monkeypatch.setenv("KETO_METHODS", "keto_toy_methods:Toy, keto_toy_methods:ToyLearned")
    monkeypatch.delitem(sys.modules, "keto_toy_methods", raising=False)
    yield ("toy", "toy-learned")
    sys.modules.pop("keto_toy_methods", None)
