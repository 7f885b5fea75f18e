"""``keto render``: the keypoint grid, replaying an evaluated episode, clips, and bad input."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
from matplotlib.colors import to_rgb

from conftest import one_error_line
from keto.cli import main
from keto.evaluation import EvalConfig, policy_rng
from keto.render import FUNCTION_COLOUR, GRASP_COLOUR

GRID_TASKS = ("hammer", "push", "reach")
GRID_TOOLS, GRID_COUNT, GRID_SEED = "test/other", 2, 5


def _rgb(colour: str) -> np.ndarray:
    return np.array(to_rgb(colour)) * 255


# ----------------------------------------------------------------------------------------- grid

@pytest.fixture(scope="module")
def grid(tmp_path_factory, isolated_cache):
    folder = tmp_path_factory.mktemp("grid")
    out = folder / "grid.png"
    code = main(["render", "--grid", "--tasks", ",".join(GRID_TASKS), "--policy", "keto", "--tools", GRID_TOOLS,
                 "--count", str(GRID_COUNT), "--seed", str(GRID_SEED), "--out", str(out)])
    assert code == 0
    return folder, iio.imread(out)[..., :3].astype(np.int16), json.loads((folder / "grid.json").read_text())


def test_grid_writes_a_png_and_its_json(grid, capsys):
    folder, _, doc = grid
    assert sorted(p.name for p in folder.iterdir()) == ["grid.json", "grid.png"]
    assert doc["kind"] == "keto-keypoint-grid"
    assert (doc["policy"], doc["tools"], doc["seed"], doc["count"]) == ("keto", GRID_TOOLS, GRID_SEED, GRID_COUNT)
    assert doc["tasks"] == list(GRID_TASKS)
    assert len(doc["cells"]) == GRID_COUNT * len(GRID_TASKS)
    assert [(c["row"], c["column"], c["task"]) for c in doc["cells"]] == \
        [(r, c, t) for r in range(GRID_COUNT) for c, t in enumerate(GRID_TASKS)]
    for cell in doc["cells"]:  # row i is episode i of keto evaluate --seed S: seed S+i, tool i
        assert cell["seed"] == GRID_SEED + cell["row"]
        assert cell["tool"] == f"{GRID_TOOLS}/{cell['row']:04d}"
        assert np.isclose(np.linalg.norm(cell["effect_direction"]), 1.0)


def test_grid_png_is_rows_of_tools_by_columns_of_tasks(grid):
    _, png, doc = grid
    height, width = png.shape[:2]
    assert (doc["image"]["width"], doc["image"]["height"]) == (width, height)
    assert (doc["image"]["rows"], doc["image"]["columns"]) == (GRID_COUNT, len(GRID_TASKS))
    boxes = {(c["row"], c["column"]): c["pixels"]["box"] for c in doc["cells"]}
    for (r, c), (x0, y0, x1, y1) in boxes.items():
        assert 0 <= x0 < x1 <= width and 0 <= y0 < y1 <= height
        assert (x0, x1) == tuple(boxes[(0, c)][0::2])  # a column shares its x range
        assert (y0, y1) == tuple(boxes[(r, 0)][1::2])  # a row shares its y range
        if c > 0:
            assert x0 > boxes[(r, c - 1)][2]  # left to right, apart
        if r > 0:
            assert y0 > boxes[(r - 1, c)][3]  # top to bottom, apart
        inside = png[y0 + 2:y1 - 2, x0 + 2:x1 - 2]
        assert inside.std() > 5 and (inside < 250).all(axis=-1).mean() > 0.9  # a rendered scene, not blank
        gap = png[y0:y1, x1 + 3]
        assert (gap >= 250).all()  # white between cells
    # three cells of a row: the same tool in the same pose, only the keypoints differ
    for r in range(GRID_COUNT):
        x0, y0, x1, y1 = boxes[(r, 0)]
        first = png[y0:y1, x0:x1]
        for c in range(1, len(GRID_TASKS)):
            bx0, by0, bx1, by1 = boxes[(r, c)]
            same = (np.abs(png[by0:by1, bx0:bx1] - first).max(axis=-1) <= 3).mean()
            assert same > 0.85, (r, c, same)
    x0, y0, x1, y1 = boxes[(0, 0)]
    bx0, by0, bx1, by1 = boxes[(1, 0)]
    assert (np.abs(png[by0:by1, bx0:bx1] - png[y0:y1, x0:x1]).max(axis=-1) <= 3).mean() < 0.85  # another tool


def test_grid_draws_the_keypoints_where_the_json_says(grid):
    _, png, doc = grid
    for cell in doc["cells"]:
        (fx, fy), (gx, gy) = cell["pixels"]["function"], cell["pixels"]["grasp"]
        x0, y0, x1, y1 = cell["pixels"]["box"]
        assert x0 <= fx < x1 and y0 <= fy < y1 and x0 <= gx < x1 and y0 <= gy < y1
        assert np.abs(png[round(fy), round(fx)] - _rgb(FUNCTION_COLOUR)).max() <= 12, cell
        if np.hypot(fx - gx, fy - gy) > 14:  # the function star is drawn on top
            assert np.abs(png[round(gy), round(gx)] - _rgb(GRASP_COLOUR)).max() <= 12, cell


def test_grid_keypoints_are_what_the_policy_predicts(grid):
    from keto.env import KetoEnv
    from keto.methods import make_policy

    _, _, doc = grid
    cells = {(c["row"], c["task"]): c for c in doc["cells"]}
    for task in GRID_TASKS:
        env = KetoEnv(task, GRID_TOOLS)  # the task's own world, as keto evaluate builds it
        policy = make_policy("keto", task)
        for row in range(GRID_COUNT):
            seed = GRID_SEED + row
            obs, info = env.reset(seed=seed, options={"tool_index": row})
            kp = policy.keypoints(obs, policy_rng(seed))
            cell = cells[(row, task)]
            assert cell["tool"] == info["tool"]
            for name in ("grasp", "function", "effect"):
                np.testing.assert_allclose(cell[name], getattr(kp, name), rtol=0, atol=1e-9, err_msg=name)
            assert cell["grasp_yaw"] == pytest.approx(kp.grasp_yaw, abs=1e-9)
        env.close()
    # the tasks' keypoints differ on the same tool: the columns are not copies
    for row in range(GRID_COUNT):
        functions = [cells[(row, t)]["function"] for t in GRID_TASKS]
        assert min(np.linalg.norm(np.subtract(a, b)) for i, a in enumerate(functions) for b in functions[i + 1:]) > 0.005


# -------------------------------------------------------------------------------- replay episodes

@pytest.fixture(scope="module")
def evaluated(tmp_path_factory, isolated_cache):
    folder = tmp_path_factory.mktemp("evaluated")
    results = folder / "results.json"
    assert main(["evaluate", "--task", "hammer", "--policy", "keto", "--tools", "test/other", "--episodes", "2",
                 "--seed", "3", "--quiet", "--json", str(results)]) == 0
    return results


def test_replay_of_an_evaluated_episode_matches_its_record(evaluated, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr("keto.render.CLIP_EVERY", 32)  # a quarter of the frames: the same episode, faster
    records = json.loads(evaluated.read_text())["records"]
    capsys.readouterr()
    for index in (0, 1):  # on this machine one failure (task_failed), then a success
        record = records[index]
        out, video = tmp_path / f"ep{index}.png", tmp_path / f"ep{index}.gif"
        args = ["render", "--from", str(evaluated), "--episode", str(index), "--out", str(out)]
        code = main(args + (["--video", str(video)] if index == 1 else []))
        captured = capsys.readouterr()
        assert code == 0, captured.err
        assert captured.err == ""
        status = "success" if record["success"] else f"failure ({record['failure']})"
        assert captured.out.strip().endswith(f"(seed {record['seed']}, {record['tool']}): {status}")
        assert iio.imread(out).shape[:2] == (600, 600)
    frames = iio.imread(tmp_path / "ep1.gif")
    assert frames.ndim == 4 and frames.shape[1:] == (240, 320, 3) and len(frames) > 10
    assert np.abs(frames[-1].astype(int) - frames[0].astype(int)).max(axis=-1).mean() > 1  # the robot moved
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ep0.png", "ep1.gif", "ep1.png"]


def test_replay_records_an_mp4_clip(evaluated, tmp_path, capsys, monkeypatch):
    pytest.importorskip("imageio_ffmpeg", reason="MP4 clips need the [video] extra")
    monkeypatch.setattr("keto.render.CLIP_EVERY", 32)
    video = tmp_path / "ep1.mp4"
    assert main(["render", "--from", str(evaluated), "--episode", "1", "--out", str(tmp_path / "ep1.png"),
                 "--video", str(video)]) == 0, capsys.readouterr().err
    frames = iio.imread(video, plugin="pyav") if _has_pyav() else np.stack(list(_ffmpeg_frames(video)))
    assert frames.shape[1:3] == (240, 320) and len(frames) > 10
    assert np.abs(frames[-1].astype(int) - frames[0].astype(int)).max(axis=-1).mean() > 1  # the robot moved


def _has_pyav() -> bool:
    import importlib.util

    return importlib.util.find_spec("av") is not None


def _ffmpeg_frames(path: Path):
    import imageio.v2 as iio2

    with iio2.get_reader(str(path), format="FFMPEG") as reader:
        yield from reader


def test_replay_that_differs_from_its_record_says_so(evaluated, tmp_path, capsys):
    result = json.loads(evaluated.read_text())
    record = result["records"][1]
    record["success"] = not record["success"]
    record["failure"] = None if record["success"] else "task_failed"
    tampered = tmp_path / "tampered.json"
    tampered.write_text(json.dumps(result))
    capsys.readouterr()
    code = main(["render", "--from", str(tampered), "--episode", "1", "--out", str(tmp_path / "ep.png")])
    captured = capsys.readouterr()
    assert code == 1
    lines = captured.err.splitlines()
    assert len(lines) == 1 and "differs from its record" in lines[0] and "success" in lines[0], captured.err


# ------------------------------------------------------------------------------------- bad input

@pytest.fixture
def small_results(tmp_path) -> Path:
    """A results JSON of one noop episode, written by hand."""
    path = tmp_path / "small.json"
    config = asdict(EvalConfig(task="reach", policy="noop", episodes=1))
    record = {"episode": 0, "seed": 0, "tool": "test/hammer/0000", "success": False, "grasped": False,
              "failure": "grasp_failed"}
    path.write_text(json.dumps({"config": config, "records": [record]}))
    return path


@pytest.mark.parametrize("args, problem", [
    (["--grid", "--tasks", "hammer,nail"], "nail"),
    (["--grid", "--tasks", "hammer,hammer"], "twice"),
    (["--grid", "--count", "0"], "--count"),
    (["--grid", "--count", "-2"], "--count"),
    (["--grid", "--policy", "noop"], "keypoints"),
    (["--grid", "--policy", "end-to-end"], "keypoint policies: heuristic, oracle, keto, template"),
    (["--grid", "--video", "{tmp}/v.gif"], "--video"),
    (["--grid", "--checkpoint", "{tmp}"], "TASK=FOLDER"),
    (["--grid", "--out", "{tmp}/grid.jpg"], ".png"),
    (["--grid", "--out", "{tmp}/clash.png"], "not a keypoint grid JSON"),
    (["--tasks", "hammer"], "--grid"),
    (["--from", "{tmp}/missing.json", "--episode", "0"], "no such file"),
    (["--from", "{tmp}/corrupt.json", "--episode", "0"], "not valid JSON"),
    (["--from", "{tmp}/other.json", "--episode", "0"], "not a results JSON"),
    (["--from", "{results}", "--episode", "1"], "out of range"),
    (["--from", "{results}"], "--episode"),
    (["--from", "{results}", "--episode", "0", "--task", "push"], "--task"),
    (["--episode", "0"], "--from"),
    (["--from", "{results}", "--episode", "0", "--video", "{tmp}/clip.avi"], ".gif or .mp4"),
    (["--from", "{results}", "--episode", "0", "--video", "{tmp}/clip.mp4", "--no-ffmpeg"], "imageio-ffmpeg"),
    (["--task", "nail"], "nail"),
], ids=["grid-task", "grid-task-twice", "count-zero", "count-negative", "grid-noop", "grid-end-to-end", "grid-video",
        "grid-checkpoint", "grid-suffix", "grid-json-clash", "tasks-without-grid", "from-missing", "from-corrupt",
        "from-not-results", "episode-out-of-range", "from-without-episode", "from-with-task",
        "episode-without-from", "video-suffix", "mp4-without-ffmpeg", "task"])
def test_render_bad_input_is_one_error_line(args, problem, tmp_path, small_results, capsys, monkeypatch):
    (tmp_path / "corrupt.json").write_text('{"config": {"task": "hammer"}, "records": [')
    (tmp_path / "other.json").write_text('{"something": "else"}\n')
    (tmp_path / "clash.json").write_text('{"mine": "keep"}\n')
    out = tmp_path / "out.png"
    out.write_bytes(b"an earlier picture")
    if "--no-ffmpeg" in args:  # as on a machine without imageio-ffmpeg, whatever this one has
        import importlib.util

        real = importlib.util.find_spec
        monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "imageio_ffmpeg"
                            else real(name, *a))
        args = [a for a in args if a != "--no-ffmpeg"]
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    args = [a.format(tmp=tmp_path, results=small_results) for a in args]
    if "--out" not in args:
        args += ["--out", str(out)]
    assert main(["render", *args]) == 2
    assert problem in one_error_line(capsys)
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before  # nothing written, nothing lost
