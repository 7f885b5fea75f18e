"""Episode datasets: collect, read back, every task's measurements, resume, SIGKILL safety, corrupt parts,
bad input, format versions, export, Ray."""

from __future__ import annotations

import glob
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from keto.cli import main
from keto.data import FIELDS, FILL, NUMERIC_FIELDS, STRING_FIELDS, Schema, open_dataset
from keto.data.collect import CollectConfig, ShardWriter, collect
from keto.data.schema import WALL_CLOCK_FIELDS, record_to_row
from keto.data.store import META_NAME, CorruptPart, new_meta, read_part, tool_family, write_part
from keto.env import measurements
from keto.errors import KetoError
from keto.evaluation import EvalConfig, Runner
from keto.tasks import TASKS, Measurement

SEED = 10  # the fixture dataset's first seed


@pytest.fixture(scope="module")
def oracle_ds(tmp_path_factory, isolated_cache):
    """4 oracle episodes (seeds 10-13), 2 workers."""
    out = tmp_path_factory.mktemp("oracle") / "ds"
    info = collect(CollectConfig(out=out, task="hammer", policy="oracle", tools="test/hammer", episodes=4,
                                 seed=SEED, workers=2), progress=False)
    assert info["collected"] == 4 and info["missing"] == 0
    return out


@pytest.fixture(scope="module")
def oracle_runner(isolated_cache):
    return Runner(EvalConfig(task="hammer", policy="oracle", tools="test/hammer", seed=SEED))


def replay(runner: Runner, seed: int) -> dict:
    """What an uninterrupted, in-process run stores for ``seed``."""
    return record_to_row(runner.episode(seed - runner.config.seed, keep_data=True), runner.config.task)


def same(a: dict, b: dict) -> bool:
    """Every field (measurements included) equal, NaN equal to NaN, wall-clock fields aside."""
    names = set(a) - {"family"}
    if names != set(b) - {"family"}:
        return False
    for name in names - set(WALL_CLOCK_FIELDS):
        x, y = np.asarray(a[name]), np.asarray(b[name])
        if x.dtype.kind == "f" or y.dtype.kind == "f":
            if not np.array_equal(x, y, equal_nan=True):
                return False
        elif not np.array_equal(x, y):
            return False
    return True


def noop(out: Path, episodes: int, seed: int = 0, **kw) -> dict:
    return collect(CollectConfig(out=out, task="hammer", policy="noop", tools="test/hammer", episodes=episodes,
                                 seed=seed, **kw), progress=False)


def parts(out: Path) -> list[str]:
    return sorted(glob.glob(str(out / "shards" / "*" / "part-*.h5")))


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "keto.cli", *args]


# ---------------------------------------------------------------------------- read back

def test_collect_reads_back_every_field(oracle_ds, oracle_runner):
    ds = open_dataset(oracle_ds)
    assert len(ds) == 4
    assert ds.seeds.tolist() == [10, 11, 12, 13]
    meta = json.loads((oracle_ds / "dataset.json").read_text())
    assert (meta["task"], meta["policy"], meta["tools"], meta["origin_seed"]) == ("hammer", "oracle", "test/hammer", 10)
    assert meta["keto_version"] and meta["policy_version"] == "1"
    assert len(glob.glob(str(oracle_ds / "shards" / "shard-*"))) == 2  # one shard per worker
    ep = ds[0]
    assert ds.fields == FIELDS + tuple(m.name for m in measurements("hammer"))
    assert set(ds.fields) <= set(ep) and {"peg_driven", "slip", "detail"} <= set(ds.measurements)
    assert ep["peg_driven"] > 0 and isinstance(ep["detail"], str)
    assert ep["points"].dtype == np.float32 and ep["points"].shape == (1024, 3)
    assert ep["keypoints"].dtype == np.float64 and ep["keypoints"].shape == (3, 3)
    assert ep["grasp"].shape == (4,) and ep["final_pose"].shape == (3,) and ep["action"].shape == (7,)
    assert ep["target"].dtype == np.float32 and ep["target"].shape == (3,) and ep["receiver"].shape == (3,)
    assert isinstance(ep["success"], bool) and isinstance(ep["grasped"], bool)
    assert ep["tool"] == "test/hammer/0000" and ep["family"] == "hammer"
    assert ep["seed"] == 10 and ep["episode"] == 0
    assert (ep["task"], ep["policy"], ep["policy_version"]) == ("hammer", "oracle", "1")
    assert ep["failure"] == "" if ep["success"] else ep["failure"]
    assert np.isfinite(ep["keypoints"]).all()
    np.testing.assert_array_equal(ep["grasp"][:3], ep["action"][:3])
    np.testing.assert_array_equal(ep["final_pose"], ep["action"][4:])
    # the same numbers as an in-process run of the same episode
    for i in (0, 3):
        assert same(ds[i], replay(oracle_runner, int(ds.seeds[i])))
    arrays = ds.arrays()
    for name, (dtype, shape) in NUMERIC_FIELDS.items():
        assert arrays[name].dtype == np.dtype(dtype), name
        assert arrays[name].shape[0] == 4 and len(arrays[name].shape) == 1 + len(shape), name
    assert arrays["points"].shape == (4, 1024, 3)
    for name in STRING_FIELDS:
        assert arrays[name].dtype.kind == "U" and arrays[name].shape == (4,)
    for m in measurements("hammer"):
        assert arrays[m.name].shape == (4, *m.shape), m.name
        assert arrays[m.name].dtype.kind == ("U" if m.dtype == "str" else np.dtype(m.dtype).kind), m.name
    assert arrays["seed"].tolist() == [10, 11, 12, 13]
    assert arrays["tool"].tolist() == [f"test/hammer/{i:04d}" for i in range(4)]
    info = ds.info()
    assert info["episodes"] == 4 and info["shards"] == 2 and info["corrupt_parts"] == []
    index = json.loads((oracle_ds / "index.json").read_text())
    assert sorted(int(s) for s in index["seeds"]) == [10, 11, 12, 13]
    with pytest.raises(IndexError):
        ds[4]


def test_noop_keypoints_are_nan_and_family(tmp_path):
    assert tool_family("test/hammer/0007") == "hammer"
    assert tool_family("train/other/0001") == "other"
    assert tool_family("my_mallet") == "user" and tool_family("a/b/c") == "user"
    out = tmp_path / "ds"
    noop(out, 2)
    ds = open_dataset(out)
    ep = ds[1]
    assert np.isnan(ep["keypoints"]).all()
    assert ep["failure"] == "grasp_failed" and not ep["success"] and not ep["grasped"]
    assert ep["grasp"][3] == ep["action"][3]
    assert np.isnan(ep["peg_driven"])  # the tool never acted: not measured, stored as the fill


# ----------------------------------------------------------------------- measurements

def _write_dataset(out: Path, task: str, rows: list[dict]) -> None:
    """``rows`` as a dataset of ``task``, through the collector's own writer."""
    out.mkdir()
    (out / META_NAME).write_text(json.dumps(new_meta(task, policy="oracle", tools="test/hammer", layout="fixed")))
    writer = ShardWriter(out / "shards" / "shard-000", 2, {"task": task, "policy": "oracle"}, Schema.for_task(task))
    for row in rows:
        writer.add(row)
    writer.close()


@pytest.mark.parametrize("task", list(TASKS))
def test_every_measurement_of_every_task_survives_a_dataset(task, tmp_path):
    record = Runner(EvalConfig(task=task, policy="oracle", tools="test/hammer", seed=5)).episode(0, keep_data=True)
    declared = measurements(task)
    # the tool acted, so the record holds everything the task declares, as plain JSON values
    assert [m.name for m in declared if m.name not in record] == []
    for m in declared:
        assert json.loads(json.dumps(record[m.name])) == record[m.name], m.name
        assert isinstance(record[m.name], list) == bool(m.shape), m.name
    _write_dataset(tmp_path / "ds", task, [record_to_row(record, task)])
    ds = open_dataset(tmp_path / "ds", verify="all")
    assert ds.measurements == tuple(m.name for m in declared)
    ep, arrays = ds[0], ds.arrays()
    for m in declared:
        stored = np.asarray(ep[m.name])
        assert stored.shape == m.shape and arrays[m.name].shape == (1, *m.shape), m.name
        if m.dtype == "str":
            assert ep[m.name] == record[m.name] and arrays[m.name][0] == record[m.name], m.name
        else:
            assert stored.dtype == np.dtype(m.dtype), m.name
            np.testing.assert_array_equal(stored, np.asarray(record[m.name], dtype=m.dtype), err_msg=m.name)
            np.testing.assert_array_equal(arrays[m.name][0], stored, err_msg=m.name)
    if task == "push":  # three cylinders: three numbers, each measured
        assert ep["moved"].shape == (3,) and np.isfinite(ep["moved"]).all()


def test_every_dtype_and_shape_round_trips_with_fills(tmp_path):
    schema = Schema((Measurement("x", (2,)), Measurement("steps", (3,), "int64"), Measurement("flag", (), "bool"),
                     Measurement("links", (2,), "str"), Measurement("note", (), "str"), Measurement("gone", (2, 2))))
    base = {"seed": 0, "episode": 0, "points": np.zeros((5, 3)), "keypoints": np.zeros((3, 3)), "action": np.zeros(7),
            "grasp_yaw": 0.0, "target": np.zeros(3), "receiver": np.zeros(3), "success": True, "grasped": True,
            "tool": "t", "failure": None, "policy": "p", "policy_version": "1"}
    full = {**base, "x": [0.1, np.nan], "steps": [1, 0, 7], "flag": True, "links": ["hand", "ünïcode"],
            "note": "a b", "gone": [[1.0, 2.0], [3.0, 4.0]]}
    empty = {**base, "seed": 1, "episode": 1}  # measured nothing
    path = tmp_path / "part-000001.h5"
    write_part(path, [schema.row(full, "t"), schema.row(empty, "t")], {"task": "t"}, schema)
    columns, attrs = read_part(path, schema)
    assert Schema.from_json(attrs["measurements"]) == schema
    np.testing.assert_array_equal(columns["x"], [[0.1, np.nan], [np.nan, np.nan]])
    assert columns["steps"].dtype == np.int64 and columns["steps"].tolist() == [[1, 0, 7], [FILL["int64"]] * 3]
    assert columns["flag"].dtype == np.bool_ and columns["flag"].tolist() == [True, FILL["bool"]]
    assert columns["links"].tolist() == [["hand", "ünïcode"], ["", ""]] and columns["note"].tolist() == ["a b", ""]
    assert columns["gone"].shape == (2, 2, 2)
    # a part of other measurements is refused, not misread
    with pytest.raises(CorruptPart, match="measurements"):
        read_part(path, Schema(schema.measurements[:-1]))
    # what a task gets wrong fails loudly instead of storing wrong numbers
    for bad in ({"steps": [1.5, 0, 0]}, {"x": [1.0, 2.0, 3.0]}, {"flag": 2}, {"x": "far"}):
        with pytest.raises(ValueError, match="measurement"):
            schema.row({**full, **bad}, "t")
    with pytest.raises(ValueError, match="clashes"):
        Schema((Measurement("success"),))


def test_an_older_dataset_format_is_refused_by_version(tmp_path, capsys):
    out = tmp_path / "ds"
    noop(out, 1)
    meta = json.loads((out / META_NAME).read_text())
    (out / META_NAME).write_text(json.dumps({**meta, "format_version": 1}))
    with pytest.raises(KetoError, match="format version 1; this keto reads version 2"):
        open_dataset(out)
    assert "format version 1" in _one_line_error(capsys, ["dataset", "info", str(out)])
    assert "format version 1" in _one_line_error(capsys, ["collect", "--policy", "noop", "--episodes", "2",
                                                          "--out", str(out)])


def test_collect_refuses_to_add_to_a_dataset_measured_otherwise(tmp_path, capsys):
    out = tmp_path / "ds"
    noop(out, 1)
    meta = json.loads((out / META_NAME).read_text())
    (out / META_NAME).write_text(json.dumps({**meta, "measurements": meta["measurements"][:-1]}))
    assert "measured as" in _one_line_error(capsys, ["collect", "--policy", "noop", "--episodes", "2", "--out", str(out)])
    assert len(open_dataset(out)) == 0  # its part names all the measurements: skipped, never misread


# ------------------------------------------------------------------------------- resume

def test_resume_never_duplicates(tmp_path):
    out = tmp_path / "ds"
    first = noop(out, 4, seed=3, workers=2)
    assert first["collected"] == 4
    before = open_dataset(out)
    kept = {int(s): before.episode(int(s)) for s in before.seeds}
    again = noop(out, 6, seed=3, workers=2)
    assert again["already_stored"] == 4 and again["collected"] == 2
    ds = open_dataset(out)
    assert ds.seeds.tolist() == list(range(3, 9))
    assert len(set(ds.arrays(("seed",))["seed"].tolist())) == 6
    for seed, ep in kept.items():
        assert same(ds.episode(seed), ep)
        assert ds.episode(seed)["seconds"] == ep["seconds"]  # the stored episode itself, untouched
    # nothing left to do: a third run collects nothing
    third = noop(out, 6, seed=3)
    assert third["collected"] == 0 and third["dataset_episodes"] == 6


def test_merged_parts_and_superseded_leftovers(tmp_path):
    out = tmp_path / "ds"
    noop(out, 5, part_size=2)  # merges every 2 episodes: parts of 2, 2 and 1
    ds = open_dataset(out)
    assert len(ds) == 5 and len(parts(out)) == 3
    # a kill between a merge's rename and its deletions: the singles are still there
    shard = out / "shards" / "shard-000"
    rows = [record_to_row({**ds.episode(s), "grasp_yaw": ds.episode(s)["grasp"][3]}, "hammer") for s in (0, 1)]
    (out / "shards" / ds.scan.location[0][0]).unlink()  # the merged part of seeds 0 and 1, rebuilt below
    attrs = {"task": "hammer", "policy": "noop", "policy_version": "1", "tools": "test/hammer", "layout": "fixed"}
    write_part(shard / "part-000090.h5", rows[:1], attrs, ds.schema)
    write_part(shard / "part-000091.h5", rows[1:], attrs, ds.schema)
    write_part(shard / "part-000092.h5", rows, dict(attrs, supersedes=["part-000090.h5", "part-000091.h5"]), ds.schema)
    (shard / "part-000093.h5.tmp").write_bytes(b"half a part")  # a write cut short
    ds = open_dataset(out, verify="all")
    assert ds.seeds.tolist() == [0, 1, 2, 3, 4] and not ds.scan.duplicates
    assert sorted(ds.scan.superseded) == ["shard-000/part-000090.h5", "shard-000/part-000091.h5"]
    noop(out, 5)  # the collector cleans up: superseded parts and temporary files go
    assert not (shard / "part-000090.h5").exists() and not (shard / "part-000093.h5.tmp").exists()
    assert open_dataset(out).seeds.tolist() == [0, 1, 2, 3, 4]


# ------------------------------------------------------------------------------ SIGKILL

def test_sigkill_loses_nothing_written_and_resumes(tmp_path, oracle_runner):
    out = tmp_path / "ds"
    n = 16
    args = cli("collect", "--task", "hammer", "--policy", "oracle", "--tools", "test/hammer", "--episodes", str(n),
               "--seed", str(SEED), "--workers", "2", "--part-size", "3", "--out", str(out), "--quiet")
    proc = subprocess.Popen(args, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60
        while not parts(out) and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.02)
        assert parts(out), "no part appeared"
        time.sleep(0.7)  # let a few more episodes (and maybe a merge) be in flight
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    stored = []
    for path in parts(out):  # every part left is complete and readable
        columns, _ = read_part(Path(path))
        stored += columns["seed"].tolist()
    partial = open_dataset(out, verify="all")
    assert 0 < len(partial) < n and not partial.corrupt
    assert set(partial.seeds.tolist()) <= set(stored)
    done = subprocess.run(args, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert f"{len(partial)} already stored" in done.stdout
    ds = open_dataset(out, verify="all")
    assert ds.seeds.tolist() == list(range(SEED, SEED + n))
    assert len(set(ds.arrays(("seed",))["seed"].tolist())) == n and not ds.scan.duplicates
    assert not glob.glob(str(out / "shards" / "*" / "*.tmp"))
    for seed in (SEED, int(partial.seeds[-1]), SEED + n - 1):  # same as an uninterrupted run
        assert same(ds.episode(seed), replay(oracle_runner, seed)), seed


# ----------------------------------------------------------------------------- corrupt

def test_corrupt_parts_are_reported_skipped_and_recollected(tmp_path, capsys):
    out = tmp_path / "ds"
    noop(out, 6, workers=2, part_size=1)  # one part per episode
    original = open_dataset(out)
    files = parts(out)
    assert len(files) == 6
    garbage, truncated, flipped = (Path(files[i]) for i in (0, 1, 2))
    lost = {int(read_part(p)[0]["seed"][0]) for p in (garbage, truncated, flipped)}
    before = {seed: original.episode(seed) for seed in lost}
    garbage.write_bytes(os.urandom(garbage.stat().st_size))
    data = truncated.read_bytes()
    truncated.write_bytes(data[: len(data) // 2])
    import h5py  # flip bytes inside the point cloud's chunk: only the checksum can tell
    with h5py.File(flipped, "r") as f:
        offset = f["points"].id.get_chunk_info(0).byte_offset
    with open(flipped, "r+b") as f:
        f.seek(offset + 100)
        f.write(b"\x55" * 16)
    capsys.readouterr()
    assert main(["dataset", "info", str(out)]) == 0
    captured = capsys.readouterr()
    for path in (garbage, truncated, flipped):
        assert path.name in captured.err and path.name in captured.out
    assert "episodes: 3" in captured.out
    ds = open_dataset(out)
    assert len(ds) == 3 and not lost & set(ds.seeds.tolist())
    with pytest.raises(CorruptPart):
        read_part(flipped)
    info = noop(out, 6, workers=2)
    assert info["collected"] == 3
    err = capsys.readouterr().err
    assert garbage.name in err and "moved" in err
    for path in (garbage, truncated, flipped):
        assert not path.exists() and path.with_name(path.name + ".corrupt").exists()  # moved aside, not deleted
    ds = open_dataset(out, verify="all")
    assert ds.seeds.tolist() == list(range(6)) and not ds.corrupt
    for seed in lost:  # collected again: the same episode as before
        assert same(ds.episode(seed), before[seed])
    assert main(["dataset", "info", str(out)]) == 0
    assert "moved aside earlier" in capsys.readouterr().out


# --------------------------------------------------------------------------- bad input

def _one_line_error(capsys, argv) -> str:
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("keto: error: ") and err.count("\n") == 1, err
    return err


def test_bad_inputs_exit_2_and_lose_nothing(tmp_path, capsys, monkeypatch):
    out = tmp_path / "ds"
    noop(out, 2)
    snapshot = {p: Path(p).read_bytes() for p in glob.glob(str(out / "**" / "*"), recursive=True) if Path(p).is_file()}
    base = ["collect", "--tools", "test/hammer", "--episodes", "2", "--out", str(out)]
    assert "unknown task" in _one_line_error(capsys, base + ["--task", "juggle"])
    assert "unknown policy" in _one_line_error(capsys, base + ["--policy", "telepathy"])
    assert "tool set" in _one_line_error(capsys, ["collect", "--tools", "test/nope", "--out", str(tmp_path / "new")])
    assert not (tmp_path / "new").exists()
    assert "at least 1" in _one_line_error(capsys, base + ["--episodes", "0"])
    assert "at least 1" in _one_line_error(capsys, base + ["--workers", "-1"])
    assert "non-negative" in _one_line_error(capsys, base + ["--seed", "-3"])
    assert "backend" in _one_line_error(capsys, base + ["--policy", "noop", "--backend", "mpi"])
    # a dataset of another task or policy: never mixed
    assert "refusing to mix" in _one_line_error(capsys, base + ["--task", "push", "--policy", "noop"])
    assert "refusing to mix" in _one_line_error(capsys, base + ["--policy", "oracle"])
    assert "refusing to mix" in _one_line_error(capsys, ["collect", "--policy", "noop", "--tools", "test/hammer:5",
                                                         "--out", str(out)])
    after = {p: Path(p).read_bytes() for p in glob.glob(str(out / "**" / "*"), recursive=True) if Path(p).is_file()}
    assert after == snapshot
    # --out: a file, inside a file, a folder of something else, another kind of dataset.json
    afile = tmp_path / "file.txt"
    afile.write_text("x")
    noop_args = ["collect", "--policy", "noop", "--episodes", "1", "--out"]
    assert "not a folder" in _one_line_error(capsys, noop_args + [str(afile)])
    assert "not a folder" in _one_line_error(capsys, noop_args + [str(afile / "sub")])
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    assert "not a keto dataset" in _one_line_error(capsys, noop_args + [str(other)])
    (other / "dataset.json").write_text(json.dumps({"format": "something-else"}))
    assert "different kind of data" in _one_line_error(capsys, noop_args + [str(other)])
    assert (other / "notes.txt").read_text() == "mine"
    if os.geteuid() != 0:  # root writes anywhere
        locked = tmp_path / "locked"
        locked.mkdir()
        locked.chmod(0o500)
        try:
            assert "not writable" in _one_line_error(capsys, noop_args + [str(locked)])
        finally:
            locked.chmod(0o700)
    # ray not installed: a clear line
    monkeypatch.setitem(sys.modules, "ray", None)
    assert "needs ray" in _one_line_error(capsys, noop_args + [str(tmp_path / "r"), "--backend", "ray"])
    assert not (tmp_path / "r").exists()
    # dataset commands
    assert "not a folder" in _one_line_error(capsys, ["dataset", "info", str(tmp_path / "nowhere")])
    assert "not a keto dataset" in _one_line_error(capsys, ["dataset", "info", str(tmp_path)])
    assert "format" in _one_line_error(capsys, ["dataset", "export", str(out), "--format", "csv", "--out", "x"])


def test_bad_input_from_the_real_command(tmp_path):
    res = subprocess.run(cli("collect", "--episodes", "-2", "--out", str(tmp_path / "d")), capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 2 and res.stderr.count("\n") == 1 and "--episodes" in res.stderr
    assert not (tmp_path / "d").exists()


# ----------------------------------------------------------------------- info and export

def test_info_counts(oracle_ds, capsys):
    capsys.readouterr()
    assert main(["dataset", "info", str(oracle_ds)]) == 0
    text = capsys.readouterr().out
    assert "episodes: 4" in text and "family hammer" in text and "2 shards" in text
    assert "corrupt parts: none" in text and "grasp success" in text and "failures" in text
    assert main(["dataset", "info", str(oracle_ds), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["episodes"] == 4 and info["families"]["hammer"]["episodes"] == 4 and info["size_bytes"] > 0


def test_export_npz_round_trip(oracle_ds, tmp_path, capsys):
    target = tmp_path / "all.npz"
    assert main(["dataset", "export", str(oracle_ds), "--format", "npz", "--out", str(target)]) == 0
    ds = open_dataset(oracle_ds)
    arrays = ds.arrays()
    with np.load(target, allow_pickle=False) as z:
        assert z["seed"].tolist() == [10, 11, 12, 13]
        assert set(ds.measurements) <= set(z.files)
        for name in ds.fields:
            np.testing.assert_array_equal(z[name], arrays[name])
            assert z[name].dtype == arrays[name].dtype
        assert z["family"].tolist() == ["hammer"] * 4
        assert json.loads(str(z["meta"]))["task"] == "hammer"


def test_export_lerobot(oracle_ds, tmp_path, capsys):
    target = tmp_path / "lerobot"
    assert main(["dataset", "export", str(oracle_ds), "--format", "lerobot", "--out", str(target)]) == 0
    info = json.loads((target / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 4 and info["total_frames"] == 4 and info["codebase_version"] == "v2.1"
    assert info["features"]["observation.points"]["shape"] == [1024, 3]
    assert info["features"]["action"]["shape"] == [7]
    assert info["features"]["measurement.peg_driven"] == {"dtype": "float32", "shape": [1], "names": None}
    assert info["keto"]["measurements"] == open_dataset(oracle_ds).schema.to_json()
    episodes = [json.loads(line) for line in (target / "meta" / "episodes.jsonl").read_text().splitlines()]
    assert [e["episode_index"] for e in episodes] == [0, 1, 2, 3] and [e["seed"] for e in episodes] == [10, 11, 12, 13]
    assert all(isinstance(e["measurements"]["detail"], str) for e in episodes)  # text measurements live here
    tasks = [json.loads(line) for line in (target / "meta" / "tasks.jsonl").read_text().splitlines()]
    assert tasks[0]["task_index"] == 0
    ext = info["keto"]["data_format"]
    files = sorted((target / "data" / "chunk-000").iterdir())
    assert [f.name for f in files] == [f"episode_{i:06d}.{ext}" for i in range(4)]
    ds = open_dataset(oracle_ds)
    if ext == "npz":
        with np.load(files[2]) as z:
            np.testing.assert_array_equal(z["observation.points"][0], ds[2]["points"])
            assert z["action"].shape == (1, 7) and z["episode_index"].tolist() == [2]
            np.testing.assert_allclose(z["measurement.peg_driven"], [ds[2]["peg_driven"]], rtol=1e-6)
    else:
        pq = pytest.importorskip("pyarrow.parquet")
        table = pq.read_table(files[2]).to_pydict()
        np.testing.assert_array_equal(np.array(table["observation.points"][0], dtype=np.float32), ds[2]["points"])
    # an existing, non-empty --out is refused
    assert main(["dataset", "export", str(oracle_ds), "--format", "lerobot", "--out", str(target)]) == 2


# ---------------------------------------------------------------------------------- Ray

def test_ray_backend_matches_process_backend(oracle_ds, tmp_path):
    pytest.importorskip("ray")
    out = tmp_path / "ray"
    info = collect(CollectConfig(out=out, task="hammer", policy="oracle", tools="test/hammer", episodes=3,
                                 seed=SEED, workers=2, backend="ray"), progress=False)
    assert info["collected"] == 3 and info["missing"] == 0
    ray_ds, proc_ds = open_dataset(out), open_dataset(oracle_ds)
    assert ray_ds.seeds.tolist() == [10, 11, 12]
    assert len(glob.glob(str(out / "shards" / "shard-*"))) == 2  # one shard per actor
    for seed in ray_ds.seeds.tolist():
        assert same(ray_ds.episode(seed), proc_ds.episode(seed)), seed
    shutil.rmtree(out)
