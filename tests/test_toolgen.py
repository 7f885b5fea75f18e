"""Creating tools (``keto toolgen``): the optimisation, the 3-D checks, export, determinism, the CLI."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import one_error_line
from keto import toolgen
from keto.checkpoints import default_checkpoint
from keto.cli import main
from keto.models.frame import SCALE, CanonicalFrame
from keto.models.generator import KeypointGenerator, triples_to_canonical
from keto.tools.export import load_exported

#: small optimisation settings, so every test stays fast
FAST = {"restarts": 2, "steps": 25}


@pytest.fixture(scope="module")
def model():
    return KeypointGenerator.load(default_checkpoint("push"), "push")


def _config(tmp_path: Path, **kw) -> toolgen.ToolGenConfig:
    return toolgen.ToolGenConfig(task="push", out=tmp_path, **{**FAST, **kw})


def test_canonical_frame_matches_the_networks_frame():
    rng = np.random.default_rng(3)
    points = rng.normal(size=(300, 3)) * [0.1, 0.03, 0.01]
    points[:60, 0] += 0.15
    keypoints = toolgen.TASK_KEYPOINTS["reach"]
    frame = CanonicalFrame.of(points)
    kp = keypoints.as_array()
    canon, triple = toolgen.canonical(torch.tensor(points / SCALE, dtype=torch.float32)[None],
                                      torch.tensor(kp[0] / SCALE, dtype=torch.float32),
                                      torch.tensor(kp[1] / SCALE, dtype=torch.float32),
                                      torch.tensor(keypoints.direction, dtype=torch.float32))
    np.testing.assert_allclose(canon[0].numpy(), frame.to_canonical(points), atol=1e-4)
    np.testing.assert_allclose(triple[0].numpy(), triples_to_canonical(frame, kp), atol=1e-4)


def test_optimisation_raises_the_evaluator_score(tmp_path, model):
    config = _config(tmp_path, restarts=3, steps=40)
    _, _, clouds = toolgen.tool_parts(0, 2, 0)
    comp = toolgen.optimise(model.evaluator, clouds, config.desired(), config, toolgen.tool_rng(0, 0, "optimise"))
    assert comp.score_after > comp.score_before + 0.3, (comp.score_before, comp.score_after)
    assert comp.penalties["contact"] < 1e-3 and comp.penalties["surface"] < 1e-3
    # the optimiser's own logit rose along the way
    assert comp.history[-1] > comp.history[0]


def test_overlap_and_connectivity_checks():
    parts, friction, clouds = toolgen.tool_parts(0, 2, 1)
    crossing = toolgen.compose(parts, np.array([[0, 0, 0], [0.02, 0, np.pi / 2]]), "x", "generated", friction)
    apart = toolgen.compose(parts, np.array([[0, 0, 0], [0.0, 0.3, 0]]), "y", "generated", friction)
    assert toolgen.overlap_depth(*crossing.parts) > 0.005
    assert toolgen.overlap_depth(*apart.parts) < 0
    assert toolgen.connected(crossing) and not toolgen.connected(apart)
    poses, ok = toolgen.random_composition(clouds, toolgen.tool_rng(0, 1, "control"))
    assert ok and toolgen.connected(toolgen.compose(parts, poses, "r", "random", friction))
    # every part rests on the table, none below it
    for part in crossing.parts:
        assert abs(part.mesh().vertices[:, 2].min()) < 1e-9


def test_generated_tool_is_connected_and_its_urdf_loads(tmp_path, model):
    import pybullet as p

    record = toolgen.generate_one(0, _config(tmp_path), model)
    assert record["connected"] and record["random_connected"]
    assert record["score_after"] > record["score_before"]
    for folder in (record["folder"], record["control"]):
        tool = load_exported(tmp_path / folder)
        assert len(tool.parts) == 2 and toolgen.connected(tool)
        client = p.connect(p.DIRECT)
        try:
            body = p.loadURDF(str(tmp_path / folder / "tool.urdf"), physicsClientId=client)
            assert body >= 0
            assert len(p.getCollisionShapeData(body, -1, physicsClientId=client)) == 2
            assert p.getDynamicsInfo(body, -1, physicsClientId=client)[0] == pytest.approx(tool.mass)
        finally:
            p.disconnect(client)
    assert (tmp_path / "png" / "gen-0000.png").stat().st_size > 1000
    assert json.loads((tmp_path / "records" / "gen-0000.json").read_text())["name"] == "gen-0000"


def test_same_seed_gives_identical_tools(tmp_path, model):
    texts = []
    for run in ("a", "b"):
        record = toolgen.generate_one(0, _config(tmp_path / run, seed=5), model)
        texts.append((tmp_path / run / record["folder"] / "manifest.json").read_text()
                     + (tmp_path / run / record["control"] / "manifest.json").read_text())
        assert record["connected"]
    assert texts[0] == texts[1]
    # another seed or index draws other parts
    shapes = lambda seed, index: [(p.shape, p.size) for p in toolgen.tool_parts(seed, 2, index)[0]]  # noqa: E731
    assert shapes(5, 0) == shapes(5, 0) and shapes(5, 0) != shapes(6, 0) and shapes(5, 0) != shapes(5, 1)


def test_parse_keypoints(tmp_path):
    base = toolgen.TASK_KEYPOINTS["hammer"]
    kp = toolgen.parse_keypoints('{"function": [0.1, 0.05]}', base)
    assert kp.grasp == base.grasp and kp.function == (0.1, 0.05, toolgen.KEYPOINT_HEIGHT) and kp.effect == base.effect
    path = tmp_path / "kp.json"
    path.write_text('{"grasp": [0, 0, 0.03], "function": [-0.2, 0, 0.02], "effect": [-1, 0, 0]}')
    kp = toolgen.parse_keypoints(str(path), None)
    assert kp.grasp == (0, 0, 0.03) and kp.effect == (-1.0, 0.0)
    np.testing.assert_allclose(kp.as_array()[2], [-0.2 - 0.05, 0, 0.02])


@pytest.mark.parametrize("args, message", [
    (["--task", "nope"], "unknown task 'nope'"),
    (["--task", "push", "--count", "0"], "--count must be at least 1"),
    (["--task", "push", "--parts", "1"], "--parts must be at least 2"),
    (["--task", "push", "--keypoints", "{not json"], "--keypoints: not valid JSON"),
    (["--task", "push", "--keypoints", '{"grasp": "here"}'], "--keypoints: grasp must be a list"),
    (["--task", "push", "--keypoints", '{"effect": [0, 0]}'], "effect must be a non-zero direction"),
    (["--task", "push", "--keypoints", "missing.json"], "--keypoints: no such file"),
    (["--task", "pull"], "no default keypoints for task 'pull'"),
])
def test_cli_bad_input(tmp_path, capsys, args, message):
    out = tmp_path / "run"
    assert main(["toolgen", *args, "--out", str(out)]) == 2
    assert message in one_error_line(capsys)
    assert not out.exists()


def test_cli_tiny_run_end_to_end_and_resume(tmp_path, capsys, monkeypatch):
    real = toolgen.run_toolgen
    monkeypatch.setattr(toolgen, "run_toolgen", lambda config, progress=True: real(replace(config, **FAST), progress))
    out = tmp_path / "run"
    argv = ["toolgen", "--task", "push", "--count", "1", "--episodes-per-tool", "1", "--seed", "2", "--out", str(out),
            "--quiet"]
    assert main(argv) == 0, capsys.readouterr().err
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("push: generated ") and "random " in lines[0]
    summary = json.loads((out / "summary.json").read_text())
    for arm in ("generated", "random"):
        assert summary[arm]["episodes"] == 1 and len(summary[arm]["ci95"]) == 2
    tool = summary["tools"][0]
    assert tool["name"] == "gen-0000" and tool["connected"]
    assert tool["generated"]["seeds"] == tool["random"]["seeds"] == [2]
    assert (out / "tools" / "gen-0000" / "tool.urdf").is_file() and (out / "random" / "rand-0000" / "tool.urdf").is_file()
    assert (out / "png" / "gen-0000.png").is_file() and (out / "montage.png").is_file()
    # a rerun resumes: nothing is composed or run again
    log = (out / "episodes.jsonl").read_text()
    assert main(argv) == 0
    assert (out / "episodes.jsonl").read_text() == log
    assert json.loads((out / "summary.json").read_text())["tools"] == summary["tools"]
    # other settings in the same folder are refused
    assert main([*argv, "--parts", "3"]) == 2
    assert "other settings" in one_error_line(capsys)
