"""The ``keto`` command line: evaluate, tools export / show, bench, and its error contract."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import trimesh

from conftest import one_error_line
from keto.cli import main

RESULT_KEYS = {"task", "policy", "tools", "episodes", "successes", "success_rate", "ci95", "grasp_success_rate",
               "episodes_per_second", "records"}
RECORD_KEYS = {"seed", "tool", "success", "grasped", "failure"}




# ------------------------------------------------------------------------------------ evaluate

def test_evaluate_writes_a_result(tmp_path, capsys):
    out = tmp_path / "result.json"
    code = main(["evaluate", "--task", "hammer", "--policy", "noop", "--episodes", "2", "--json", str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    lines = captured.out.splitlines()
    assert len(lines) == 1
    assert lines[0].startswith("hammer / noop / test/hammer: 0/2 succeeded")
    assert "95% CI" in lines[0] and "episodes/s" in lines[0]

    result = json.loads(out.read_text())
    assert RESULT_KEYS <= set(result)
    assert (result["task"], result["policy"], result["tools"]) == ("hammer", "noop", "test/hammer")
    assert result["episodes"] == 2 and result["successes"] == 0 and result["success_rate"] == 0.0
    assert len(result["ci95"]) == 2 and 0.0 <= result["ci95"][0] <= result["ci95"][1] <= 1.0
    assert len(result["records"]) == 2
    for i, record in enumerate(result["records"]):
        assert RECORD_KEYS <= set(record)
        assert record["seed"] == i and record["tool"] == f"test/hammer/000{i}"
        assert record["success"] is False and record["failure"] == "grasp_failed"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["result.json"]


def test_evaluate_seed_and_workers_options(tmp_path, capsys):
    out = tmp_path / "r.json"
    code = main(["evaluate", "--task", "push", "--policy", "noop", "--tools", "test/other:2", "--episodes", "2",
                 "--seed", "11", "--workers", "1", "--layout", "random", "--quiet", "--json", str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert captured.err == ""  # --quiet: no progress bar
    result = json.loads(out.read_text())
    assert result["layout"] == "random" and result["seed"] == 11
    assert [r["seed"] for r in result["records"]] == [11, 12]
    assert [r["tool"] for r in result["records"]] == ["test/other/0000", "test/other/0001"]


@pytest.fixture
def bad_mesh_folder(tmp_path) -> Path:
    folder = tmp_path / "broken"
    folder.mkdir()
    (folder / "junk.obj").write_bytes(bytes(range(256)) * 4)
    return folder


@pytest.fixture
def user_mesh_folder(tmp_path) -> Path:
    folder = tmp_path / "mine"
    folder.mkdir()
    trimesh.creation.box(extents=(0.22, 0.03, 0.02)).export(folder / "stick.obj")
    return folder


@pytest.mark.parametrize("args, problem", [
    (["--task", "nail"], "nail"),
    (["--policy", "genius"], "genius"),
    (["--tools", "test/spoons"], "test/spoons"),
    (["--tools", "test/hammer:0"], "count"),
    (["--episodes", "-1"], "--episodes"),
    (["--episodes", "abc"], "--episodes"),
    (["--episodes", "0"], "--episodes"),
    (["--workers", "0"], "--workers"),
    (["--seed", "-3"], "--seed"),
    (["--layout", "diagonal"], "diagonal"),
    (["--json", "{tmp}/missing/out.json"], "does not exist"),
    (["--json", "{tmp}"], "folder"),
    (["--tools", "{bad_mesh}"], "junk.obj"),
    (["--tools", "{user_meshes}"], "stick"),
    (["--frobnicate"], "frobnicate"),
], ids=["task", "policy", "tool-set", "tool-count", "episodes-negative", "episodes-text", "episodes-zero",
        "workers", "seed", "layout", "json-folder-missing", "json-is-folder", "malformed-mesh",
        "oracle-on-user-meshes", "unknown-option"])
def test_evaluate_bad_input_is_one_error_line(args, problem, tmp_path, bad_mesh_folder, user_mesh_folder, capsys):
    args = [a.format(tmp=tmp_path, bad_mesh=bad_mesh_folder, user_meshes=user_mesh_folder) for a in args]
    code = main(["evaluate", "--episodes", "1", *args])
    assert code == 2
    line = one_error_line(capsys)
    assert problem in line
    assert not (tmp_path / "missing").exists()


def test_failing_run_leaves_an_earlier_result_untouched(tmp_path, capsys):
    out = tmp_path / "result.json"
    out.write_text('{"earlier": "result"}\n')
    before = out.read_bytes()
    for bad in (["--task", "nail"], ["--tools", "test/spoons"], ["--episodes", "0"]):
        code = main(["evaluate", "--policy", "noop", "--episodes", "1", "--json", str(out), *bad])
        assert code == 2
        one_error_line(capsys)
        assert out.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["result.json"]


def test_no_command_prints_help_and_fails(capsys):
    assert main([]) == 2
    assert "evaluate" in capsys.readouterr().out


def test_version(capsys):
    from keto import __version__

    with pytest.raises(SystemExit) as excinfo:
        main(["--version"])
    assert excinfo.value.code == 0
    assert capsys.readouterr().out.strip() == f"keto {__version__}"


# --------------------------------------------------------------------------------------- tools

def test_tools_export_then_show(tmp_path, capsys):
    out = tmp_path / "exported"
    assert main(["tools", "export", "test/hammer", "--out", str(out), "--count", "2"]) == 0
    assert "wrote 2 tools" in capsys.readouterr().out
    folders = sorted(p.name for p in out.iterdir() if p.is_dir())
    assert folders == ["test_hammer_0000", "test_hammer_0001"]
    for folder in folders:
        assert {"tool.urdf", "manifest.json", "part_00.obj"} <= {p.name for p in (out / folder).iterdir()}

    assert main(["tools", "show", str(out)]) == 0
    table = capsys.readouterr().out.splitlines()
    rows = [line for line in table if line.startswith("test/hammer/")]
    assert [row.split()[0] for row in rows] == ["test/hammer/0000", "test/hammer/0001"]
    assert all(row.split()[-1] == "yes" for row in rows)  # exported tools keep their labels
    assert table[-1] == "2 tools"


def test_tools_show_builtin_set(capsys):
    assert main(["tools", "show", "test/other:3"]) == 0
    table = capsys.readouterr().out.splitlines()
    assert table[0].split()[:3] == ["name", "family", "kind"]
    rows = [line for line in table if line.startswith("test/other/")]
    assert [row.split()[0] for row in rows] == ["test/other/0000", "test/other/0001", "test/other/0002"]
    assert table[-1] == "3 tools"
    assert len(table) == 2 + 3 + 1  # header, rule, rows, total


@pytest.mark.parametrize("args, problem", [
    (["tools"], "export or show"),
    (["tools", "show", "test/spoons"], "test/spoons"),
    (["tools", "export", "test/hammer:2", "--out", "{tmp}/x", "--count", "5"], "--count"),
    (["tools", "export", "test/hammer", "--out", "{tmp}/x", "--count", "zero"], "--count"),
    (["tools", "show", "{bad_mesh}"], "junk.obj"),
], ids=["no-command", "unknown-set", "count-too-big", "count-text", "malformed-mesh"])
def test_tools_bad_input_is_one_error_line(args, problem, tmp_path, bad_mesh_folder, capsys):
    args = [a.format(tmp=tmp_path, bad_mesh=bad_mesh_folder) for a in args]
    assert main(args) == 2
    assert problem in one_error_line(capsys)
    assert not (tmp_path / "x").exists()


# --------------------------------------------------------------------------------------- bench

def test_bench_prints_the_time_per_episode(tmp_path, capsys):
    out = tmp_path / "bench.json"
    affinity = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    try:
        code = main(["bench", "--episodes", "1", "--json", str(out)])
    finally:
        if affinity is not None:  # the benchmark pins its process to one core
            os.sched_setaffinity(0, affinity)
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert any("per episode" in line for line in captured.out.splitlines())
    result = json.loads(out.read_text())
    assert result["episodes"] == 1 and result["mean_seconds"] > 0
    assert set(result["split_seconds"]) >= {"physics", "render", "ik", "other"}


# ------------------------------------------------------------------------------ console script

def test_installed_console_script(tmp_path):
    script = Path(sys.executable).parent / "keto"
    assert script.is_file(), f"no console script at {script}: is keto installed in this environment?"
    out = tmp_path / "r.json"
    proc = subprocess.run([str(script), "evaluate", "--task", "reach", "--policy", "noop", "--episodes", "1",
                           "--quiet", "--json", str(out)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("reach / noop / test/hammer: 0/1 succeeded")
    assert proc.stderr == ""  # not even PyBullet's build banner
    assert json.loads(out.read_text())["episodes"] == 1

