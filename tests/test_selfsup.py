"""keto selfsup: the settings it refuses before doing any work, and what identifies a run."""

import json

from conftest import one_error_line
from keto.cli import main
from keto.selfsup import SelfSupConfig


def test_selfsup_needs_a_method_that_learns(tmp_path, capsys):
    assert main(["selfsup", "--task", "reach", "--method", "heuristic", "--out", str(tmp_path / "a")]) == 2
    assert "does not learn" in one_error_line(capsys)
    assert main(["selfsup", "--task", "reach", "--method", "magic", "--out", str(tmp_path / "b")]) == 2
    assert "magic" in one_error_line(capsys)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_selfsup_refuses_a_folder_with_another_run(tmp_path, capsys):
    other = SelfSupConfig(task="reach", out=tmp_path, method="template")
    (tmp_path / "selfsup.json").write_text(json.dumps(other.to_dict()))
    assert main(["selfsup", "--task", "reach", "--out", str(tmp_path)]) == 2
    assert "other settings" in one_error_line(capsys)
    assert not (tmp_path / "data").exists()  # refused before collecting anything


def test_a_run_is_identified_by_what_decides_its_trials():
    base = SelfSupConfig(task="push", out="a", method="end-to-end")
    moved = SelfSupConfig(task="push", out="b", method="end-to-end", workers=7, rounds=9, bootstrap="elsewhere")
    assert base.identity() == moved.identity()
    assert base.identity() != SelfSupConfig(task="push", out="a", method="keto").identity()
    # a run written before the loop took a method was KETO's
    old = {k: v for k, v in SelfSupConfig(task="push", out="a").to_dict().items() if k not in ("method", "bootstrap")}
    from keto.selfsup import _identity

    assert _identity(old) == SelfSupConfig(task="push", out="a").identity()
    # the same seeds for every method: the trials of a round differ only by who acts
    assert base.round_seed(1, "other") == SelfSupConfig(task="push", out="x").round_seed(1, "other") == 150_000
    assert [base.iterations_of(r) for r in range(3)] == [3000, 4500, 6000]
