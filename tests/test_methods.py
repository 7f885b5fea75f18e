"""Methods as plug-ins: the registry, every method's policy and fit, End-to-End's grasp snap.

The per-method tests are parametrised over the registry, so a method added to it is covered
without touching this file; the plug-in tests register toy methods from a module written under
tmp_path (the ``toy_methods`` fixture in conftest.py) through ``KETO_METHODS`` alone.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from matplotlib.colors import is_color_like

from conftest import one_error_line
from keto.cli import main
from keto.errors import KetoError
from keto.evaluation import policy_rng
from keto.methods import Budget, Method, get_method, method_names, methods
from keto.policies.base import KeypointPolicy

TASK = "push"


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    """Two tiny heuristic push datasets: a (seeds 0-1, seed 0 succeeds) and b, a copy of a under
    another name (one collection is enough to tell two trial sets apart)."""
    from keto.data.collect import CollectConfig, collect

    folder = tmp_path_factory.mktemp("trials")
    collect(CollectConfig(out=folder / "a", task=TASK, policy="heuristic", tools="train/hammer", episodes=2),
            progress=False)
    shutil.copytree(folder / "a", folder / "b")
    return [folder / "a", folder / "b"]


@pytest.fixture(scope="module")
def fitted(datasets, tmp_path_factory):
    """Every learned method fitted on dataset a for 2 steps: name -> (fit folder, checkpoint)."""
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("fits")
    out = {}
    for method in methods():
        if method.trains and method.uses_fit_of is None:
            folder = root / method.name
            out[method.name] = (folder, method.fit(TASK, datasets[:1], folder, Budget(iterations=2), progress=False))
    for method in methods():
        if method.uses_fit_of is not None:
            out[method.name] = out[method.uses_fit_of]
    return out


@pytest.fixture(scope="module")
def observation():
    from keto.env import KetoEnv

    env = KetoEnv(TASK, "test/hammer")
    try:
        obs, _ = env.reset(seed=0, options={"tool_index": 0})
        yield obs, env.privileged()
    finally:
        env.close()


# ------------------------------------------------------------------------------------- registry

@pytest.mark.parametrize("name", method_names())
def test_every_method_acts_on_an_observation(name, fitted, observation):
    method = get_method(name)
    assert isinstance(method, Method) and method.name == name
    assert method.label and is_color_like(method.colour)
    checkpoint = str(fitted[name][1]) if method.trains else None
    policy = method.policy(TASK, checkpoint, 0.0)
    assert policy.name == name  # records name the method that acted
    assert isinstance(policy, KeypointPolicy) == method.keypoints
    assert policy.privileged == method.privileged
    obs, privileged = observation
    action = policy.act(obs, policy_rng(0), privileged if policy.privileged else None)
    assert action.shape == (7,) and np.all(np.isfinite(action))
    np.testing.assert_array_equal(action, method.policy(TASK, checkpoint, 0.0).act(
        obs, policy_rng(0), privileged if policy.privileged else None))  # the same seed, the same action


def test_registry_lists_each_built_in_once_with_distinct_labels():
    names = method_names()
    assert names[:8] == ("noop", "random", "heuristic", "oracle", "keto", "template", "end-to-end", "end-to-end-raw")
    assert len(set(names)) == len(names)
    assert len({m.label for m in methods()}) == len(names)
    for m in methods():
        assert m.uses_fit_of is None or get_method(m.uses_fit_of).trains


@pytest.mark.parametrize("name", [m.name for m in methods() if m.trains and m.uses_fit_of is None])
def test_a_fit_is_current_for_its_trials_and_budget_only(name, datasets, fitted):
    method = get_method(name)
    folder, checkpoint = fitted[name]
    assert checkpoint == method.checkpoint_of(folder) and checkpoint.exists()
    assert method.is_current(TASK, datasets[:1], folder, Budget(iterations=2))
    assert not method.is_current(TASK, datasets, folder, Budget(iterations=2))  # more trials since
    assert not method.is_current(TASK, datasets[:1], folder.parent / "nothing-here", Budget(iterations=2))


@pytest.mark.parametrize("name", ["keto", "end-to-end"])
def test_network_fits_warm_start_and_count_steps_from_the_first_fit(name, datasets, fitted, tmp_path):
    method = get_method(name)
    first = fitted[name][1]
    assert not method.is_current(TASK, datasets[:1], fitted[name][0], Budget(iterations=3))
    assert not method.is_current(TASK, datasets[:1], fitted[name][0], Budget(iterations=2, seed=1))
    out = method.fit(TASK, datasets, tmp_path / "next", Budget(iterations=4, warm_start=str(first)), progress=False)
    saved = json.loads((out / "config.json").read_text())
    assert saved["iterations_done"] == 4 and saved["warm_start"] == str(first)
    assert method.is_current(TASK, datasets, out, Budget(iterations=4))
    with pytest.raises(KetoError, match="adds none") as err:
        method.fit(TASK, datasets, tmp_path / "none", Budget(iterations=2, warm_start=str(first)), progress=False)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("name", ["keto", "end-to-end"])
def test_a_longer_budget_continues_a_fit_as_one_straight_fit(name, datasets, fitted, tmp_path):
    from safetensors.torch import load_file

    method = get_method(name)
    shutil.copytree(fitted[name][0], tmp_path / "continued")
    continued = method.fit(TASK, datasets[:1], tmp_path / "continued", Budget(iterations=3), progress=False)
    straight = method.fit(TASK, datasets[:1], tmp_path / "straight", Budget(iterations=3), progress=False)
    a, b = load_file(str(continued / "model.safetensors")), load_file(str(straight / "model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    steps = [int(row.split(",")[0]) for row in (continued / "metrics.csv").read_text().splitlines()[1:]]
    assert steps == [2, 3]  # continued from step 2, not started again


def test_learned_methods_without_a_checkpoint_say_what_they_need():
    with pytest.raises(KetoError, match="library") as err:
        get_method("template").policy(TASK)
    assert "\n" not in str(err.value)
    with pytest.raises(KetoError, match="no shipped end-to-end model for task 'pull'") as err:
        get_method("end-to-end").policy("pull")
    assert "\n" not in str(err.value)


def test_unknown_method_is_one_line_and_exit_2(capsys):
    with pytest.raises(KetoError, match="unknown method 'magic'.*keto"):
        get_method("magic")
    assert main(["evaluate", "--policy", "magic", "--episodes", "1"]) == 2
    line = one_error_line(capsys)
    assert "magic" in line and "end-to-end-raw" in line


# -------------------------------------------------------------------------------------- plug-ins

def test_a_plug_in_method_runs_through_keto_evaluate_in_workers(toy_methods, tmp_path, capsys):
    assert set(toy_methods) <= set(method_names())
    out = tmp_path / "toy.json"
    code = main(["evaluate", "--task", TASK, "--policy", "toy", "--tools", "test/other:2", "--episodes", "2",
                 "--workers", "2", "--quiet", "--json", str(out)])
    assert code == 0, capsys.readouterr().err
    result = json.loads(out.read_text())
    assert result["policy"] == "toy" and result["episodes"] == 2
    # the toy's NaN action reached the env in the spawned workers: no built-in policy fails this way
    assert [r["failure"] for r in result["records"]] == ["invalid_action", "invalid_action"]
    # --checkpoint is for learned methods, plug-ins included
    assert main(["evaluate", "--policy", "toy", "--checkpoint", str(out), "--episodes", "1"]) == 2
    line = one_error_line(capsys)
    assert "toy-learned" in line and "'toy'" in line


def test_a_learned_plug_in_fits_and_acts(toy_methods, datasets, tmp_path):
    method = get_method("toy-learned")
    checkpoint = method.fit(TASK, datasets, tmp_path / "fit", Budget(iterations=1))
    assert method.is_current(TASK, datasets, tmp_path / "fit", Budget(iterations=1))
    assert json.loads(checkpoint.read_text())["trials"] == 4
    assert method.policy(TASK, str(checkpoint)).name == "toy-learned"


@pytest.mark.parametrize("value, problem", [
    ("no_such_module_here:Thing", "cannot import no_such_module_here"),
    ("keto.methods.base", "not module:attr"),
    ("keto.methods.base:Nothing", "has no Nothing"),
    ("keto.methods.base:Budget", "not a keto.methods.base.Method"),
    ("keto.methods.keto:Keto", "clashes with the method of that name from keto"),
])
def test_bad_plug_ins_are_one_line_errors(value, problem, monkeypatch, capsys):
    monkeypatch.setenv("KETO_METHODS", value)
    with pytest.raises(KetoError, match=problem) as err:
        method_names()
    assert "\n" not in str(err.value) and "KETO_METHODS" in str(err.value)
    assert main(["evaluate", "--policy", "noop", "--episodes", "1"]) == 2
    assert problem in one_error_line(capsys)


# ------------------------------------------------------------------------ End-to-End's grasp snap

def _planar(x, y, yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])


def _tool_motion(action):
    """F G^-1: where the hand's final pose takes whatever it grasped (planar)."""
    return _planar(action[4], action[5], action[6]) @ np.linalg.inv(_planar(action[0], action[1], action[3]))


def test_regrasp_keeps_the_tool_where_the_action_put_it():
    from keto.policies.end_to_end import regrasp

    rng = np.random.default_rng(0)
    for _ in range(50):
        action = np.r_[rng.uniform(0.3, 0.6, 2), 0.02, rng.uniform(-np.pi, np.pi), rng.uniform(0.3, 0.6, 2),
                       rng.uniform(-np.pi, np.pi)]
        grasp = np.r_[action[:2] + rng.normal(0, 0.03, 2), 0.015, rng.uniform(-np.pi, np.pi)]
        moved = regrasp(action, grasp)
        np.testing.assert_array_equal(moved[:4], grasp)
        np.testing.assert_allclose(_tool_motion(moved), _tool_motion(action), atol=1e-12)
        # the hand turns as much as the decoded action turned it
        turn = lambda a: np.angle(np.exp(1j * (a[6] - a[3])))  # noqa: E731
        assert turn(moved) == pytest.approx(turn(action), abs=1e-12)
    np.testing.assert_allclose(regrasp(action, action[:4]), action, atol=1e-12)


def test_end_to_end_executes_a_grasp_candidate_and_raw_the_decoded_grasp(fitted, observation):
    from keto.grasping import sample_grasps, select_grasp
    from keto.policies.heuristic import validate_cloud

    obs, _ = observation
    checkpoint = str(fitted["end-to-end"][1])
    snapped_policy = get_method("end-to-end").policy(TASK, checkpoint)
    raw = get_method("end-to-end-raw").policy(TASK, checkpoint).act(obs, policy_rng(3))
    snapped = snapped_policy.act(obs, policy_rng(3))

    rng = policy_rng(3)  # replay the policy's draws: decode, then sample the robot's grasp candidates
    decoded = snapped_policy.decoded(obs, rng)
    candidates = sample_grasps(validate_cloud(obs["points"]), rng)
    assert len(candidates) > 0
    np.testing.assert_array_equal(raw, decoded)
    assert any(np.array_equal(snapped[:4], pose) for pose in candidates.poses)
    np.testing.assert_array_equal(snapped[:4], select_grasp(candidates, decoded[:3])[0])
    assert not any(np.array_equal(raw[:4], pose) for pose in candidates.poses)
    np.testing.assert_allclose(_tool_motion(snapped), _tool_motion(decoded), atol=1e-9)


def test_every_method_file_is_one_registry_line():
    """Adding a method is its file plus one line in BUILTIN: every method module is listed exactly
    once, and every line names a class of its own module."""
    import keto.methods as registry
    from keto.methods import BUILTIN

    folder = Path(registry.__file__).parent
    helpers = {"__init__", "base", "networks"}
    files = {p.stem for p in folder.glob("*.py")} - helpers
    listed = [spec.partition(":")[0].rpartition(".")[2] for spec in BUILTIN]
    assert sorted(listed) == sorted(files)
    assert len(set(listed)) == len(listed)
    for spec, method in zip(BUILTIN, registry.methods(), strict=False):
        assert type(method).__module__ == spec.partition(":")[0]
