"""The learned keypoint generator: canonical frame, invariance, checkpoints, training, KETO policy.

Everything runs at toy scale (tiny networks, a few iterations, synthetic trials made from the
built-in tools' geometry) on one CPU thread; only the policy and CLI tests use the simulator.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import one_error_line
from keto.errors import KetoError
from keto.models import CanonicalFrame, KeypointEvaluator, KeypointGenerator, NetConfig
from keto.models.frame import SCALE
from keto.models.generator import triples_to_canonical, triples_to_world
from keto.tools import builtin_set
from keto.training import TrainConfig, Trainer, TrialData, roc_auc

torch.set_num_threads(1)

NET = NetConfig(widths=(16, 32), latent=2, hidden=32, neighbours=8, points=64)
ANGLES = [np.pi / 2, np.pi, -np.pi / 2, 0.7, -2.3, 3.0]


# ------------------------------------------------------------------------------------ helpers

def place(points: np.ndarray, yaw: float, t) -> np.ndarray:
    """Planar rigid motion of (..., 3) points: xy -> R(yaw) xy + t, z unchanged."""
    c, s = np.cos(yaw), np.sin(yaw)
    out = np.array(points, dtype=np.float64, copy=True)
    out[..., :2] = out[..., :2] @ np.array([[c, s], [-s, c]]) + np.asarray(t, dtype=np.float64)
    return out


def wrap(angle: float) -> float:
    return float((angle + np.pi) % (2 * np.pi) - np.pi)


def t_cloud(rng: np.random.Generator, n: int = 600) -> np.ndarray:
    """A flat T: a long thin handle along x and a cross bar at its +x end (a clear skew)."""
    k = n // 3
    handle = np.column_stack([rng.uniform(-0.12, 0.08, n - k), rng.uniform(-0.01, 0.01, n - k),
                              rng.uniform(0.0, 0.03, n - k)])
    bar = np.column_stack([rng.uniform(0.08, 0.11, k), rng.uniform(-0.06, 0.06, k), rng.uniform(0.0, 0.03, k)])
    return np.concatenate([handle, bar])


def tool_cloud(index: int = 0, count: int = 512, seed: int = 0) -> np.ndarray:
    tool = builtin_set("train/hammer", 5)[index]
    rng = np.random.default_rng(seed)
    cloud = tool.sample_surface(count, rng)
    return cloud[rng.permutation(len(cloud))]  # like the camera's: in no particular order


def synthetic_trials(n: int = 24, seed: int = 0, points: int = 256):
    """Clouds of the train/hammer tools at random planar poses with keypoint triples taken from
    their geometry: even trials hold the handle and strike with the head (successes), odd ones
    the other way round (failures)."""
    tools = builtin_set("train/hammer", 5)
    rng = np.random.default_rng(seed)
    clouds, keypoints, success = [], [], []
    for i in range(n):
        tool = tools[i % len(tools)]
        cloud = tool.sample_surface(points, rng)
        cloud = cloud[rng.permutation(len(cloud))]
        handle = tool.sample_surface(1, rng, "handle")[0]
        head = tool.sample_surface(1, rng, "head")[0]
        ok = i % 2 == 0
        grasp, function = (handle, head) if ok else (head, handle)
        direction = np.array([0.0, 1.0 if ok else -1.0, 0.0])
        triple = np.stack([grasp, function, function + 0.05 * direction])
        yaw, t = rng.uniform(-np.pi, np.pi), np.array([0.5, 0.0]) + rng.uniform(-0.1, 0.1, 2)
        clouds.append(place(cloud, yaw, t))
        keypoints.append(place(triple, yaw, t))
        success.append(ok)
    return np.array(clouds), np.array(keypoints), np.array(success)


def train_config(iterations: int, **kw) -> TrainConfig:
    base = dict(task="push", iterations=iterations, batch=8, eval_every=10, threads=1, network=NET, seed=3)
    return TrainConfig(**{**base, **kw})


def weights(model: KeypointGenerator) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in model.state().items()}


def assert_same_weights(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys()
    different = [k for k in a if not torch.equal(a[k], b[k])]
    assert not different, f"{len(different)} tensors differ, e.g. {different[0]}"




@pytest.fixture(scope="module")
def data() -> TrialData:
    return TrialData.from_arrays(*synthetic_trials())


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory, data) -> Path:
    """A tiny push model trained for 30 iterations (a checkpoint folder)."""
    out = tmp_path_factory.mktemp("trained") / "run"
    Trainer(train_config(30), data, out).run(progress=False)
    return out


@pytest.fixture(scope="module")
def random_model() -> KeypointGenerator:
    torch.manual_seed(0)
    return KeypointGenerator("push", NET)


@pytest.fixture(scope="module")
def trained_model(trained_run) -> KeypointGenerator:
    return KeypointGenerator.load(trained_run, "push")


# ------------------------------------------------------------------------------ canonical frame

def test_frame_round_trips_points_and_directions():
    rng = np.random.default_rng(1)
    cloud = place(t_cloud(rng), 0.4, [0.5, -0.1])
    frame = CanonicalFrame.of(cloud)
    x = rng.normal(size=(7, 5, 3)) * 0.2
    np.testing.assert_allclose(frame.to_world(frame.to_canonical(x)), x, atol=1e-12)
    np.testing.assert_allclose(frame.to_canonical(frame.to_world(x)), x, atol=1e-12)
    v = rng.normal(size=(9, 2))
    np.testing.assert_allclose(frame.direction_to_world(frame.direction_to_canonical(v)), v, atol=1e-12)
    np.testing.assert_allclose(frame.direction_to_canonical(frame.direction_to_world(v)), v, atol=1e-12)
    # a rigid motion in the plane scaled by 1 / SCALE; directions keep their length and unit
    a, b = x[0, 0], x[3, 2]
    assert np.linalg.norm(frame.to_canonical(a) - frame.to_canonical(b)) == pytest.approx(
        np.linalg.norm(a - b) / SCALE)
    np.testing.assert_allclose(np.linalg.norm(frame.direction_to_canonical(v), axis=-1),
                               np.linalg.norm(v, axis=-1))
    np.testing.assert_allclose(frame.to_canonical(x)[..., 2], x[..., 2] / SCALE)  # heights are kept


def test_frame_centres_and_aligns_the_cloud():
    cloud = place(t_cloud(np.random.default_rng(2)), 1.1, [0.4, 0.2])
    canon = CanonicalFrame.of(cloud).to_canonical(cloud)
    np.testing.assert_allclose(canon[:, :2].mean(axis=0), 0.0, atol=1e-9)
    cov = np.cov(canon[:, :2].T)
    assert abs(cov[0, 1]) < 1e-9 * cov[0, 0] + 1e-12 and cov[0, 0] > cov[1, 1]  # principal axis along x
    assert np.sum(canon[:, 0] ** 3) > 0  # the sign convention: positive third moment along +x


@pytest.mark.parametrize("phi", ANGLES)
@pytest.mark.parametrize("make", ["T", "tool"])
def test_frame_follows_rigid_motions(phi, make):
    rng = np.random.default_rng(3)
    cloud = place(t_cloud(rng), 0.25, [0.5, 0.0]) if make == "T" else place(tool_cloud(), 0.25, [0.5, 0.0])
    t = np.array([-0.13, 0.21])
    before, after = CanonicalFrame.of(cloud), CanonicalFrame.of(place(cloud, phi, t))
    assert abs(wrap(after.yaw - before.yaw - phi)) < 1e-9
    np.testing.assert_allclose(after.centre, place(np.append(before.centre, 0.0), phi, t)[:2], atol=1e-12)
    # so the cloud looks the same from its own frame wherever it lies
    np.testing.assert_allclose(after.to_canonical(place(cloud, phi, t)), before.to_canonical(cloud), atol=1e-9)


def test_triples_round_trip_through_the_frame():
    cloud = place(tool_cloud(), 2.0, [0.45, 0.1])
    frame = CanonicalFrame.of(cloud)
    g, f = cloud[3], cloud[40]
    e = f + 0.05 * np.array([np.cos(0.3), np.sin(0.3), 0.0])
    world = np.stack([g, f, e])[None]
    triple = triples_to_canonical(frame, world)
    assert triple.shape == (1, 8)
    assert np.linalg.norm(triple[0, 6:8]) == pytest.approx(1.0)
    np.testing.assert_allclose(triples_to_world(frame, triple), world, atol=1e-12)


def test_trial_data_is_seen_the_same_wherever_the_tool_lies():
    points, keypoints, success = synthetic_trials(6, seed=5)
    moved = TrialData.from_arrays(place(points, 1.3, [0.1, -0.2]), place(keypoints, 1.3, [0.1, -0.2]), success)
    plain = TrialData.from_arrays(points, keypoints, success)
    np.testing.assert_allclose(moved.points, plain.points, atol=1e-5)
    np.testing.assert_allclose(moved.triples, plain.triples, atol=1e-5)
    assert moved.digest != plain.digest  # the hash is of the data as collected


# -------------------------------------------------------------------- invariance of the generator

@pytest.mark.parametrize("which", ["random", "trained"])
@pytest.mark.parametrize("phi", ANGLES)
def test_generator_predictions_move_with_the_tool(request, which, phi):
    model = request.getfixturevalue(f"{which}_model")
    cloud = place(tool_cloud(index=1), 0.4, [0.5, 0.05])
    t = np.array([0.07, -0.16])
    base = model.propose(cloud, np.random.default_rng(11), count=64)
    moved = model.propose(place(cloud, phi, t), np.random.default_rng(11), count=64)
    np.testing.assert_allclose(moved.scores, base.scores, atol=1e-6)
    np.testing.assert_allclose(moved.keypoints, place(base.keypoints, phi, t), atol=1e-4)
    assert np.all(np.isfinite(base.keypoints)) and np.all((base.scores >= 0) & (base.scores <= 1))
    assert np.all(np.diff(base.scores) <= 0)  # best first

    best, best_moved = model.best(cloud, np.random.default_rng(12)), model.best(place(cloud, phi, t),
                                                                               np.random.default_rng(12))
    np.testing.assert_allclose(best_moved.grasp, place(best.grasp, phi, t), atol=1e-4)
    np.testing.assert_allclose(best_moved.function, place(best.function, phi, t), atol=1e-4)
    np.testing.assert_allclose(best_moved.effect, place(best.effect, phi, t), atol=1e-4)
    assert abs(wrap(best_moved.grasp_yaw - best.grasp_yaw - phi)) < 1e-4


def test_generator_invariance_on_a_synthetic_t(random_model):
    cloud = t_cloud(np.random.default_rng(6))
    base = random_model.propose(cloud, np.random.default_rng(0))
    for phi in (np.pi / 2, np.pi):
        moved = random_model.propose(place(cloud, phi, [0.3, 0.3]), np.random.default_rng(0))
        np.testing.assert_allclose(moved.keypoints, place(base.keypoints, phi, [0.3, 0.3]), atol=1e-4)


def test_generator_score_moves_with_the_tool(trained_model):
    cloud = place(tool_cloud(index=2), -0.5, [0.5, 0.0])
    proposals = trained_model.propose(cloud, np.random.default_rng(3), count=16).keypoints
    phi, t = 2.2, np.array([0.1, 0.1])
    a = trained_model.score(cloud, proposals, np.random.default_rng(4))
    b = trained_model.score(place(cloud, phi, t), place(proposals, phi, t), np.random.default_rng(4))
    np.testing.assert_allclose(a, b, atol=1e-5)


# -------------------------------------------------------------------------- no batch statistics

def test_evaluator_scores_each_candidate_on_its_own(trained_model):
    evaluator = trained_model.evaluator
    gen = torch.Generator().manual_seed(0)
    points = torch.randn(1, NET.points, 3, generator=gen)
    triples = torch.randn(1, 256, 8, generator=gen)
    with torch.no_grad():
        evaluator.eval()
        together = evaluator(points, triples)[0]
        alone = torch.stack([evaluator(points, triples[:, i:i + 1])[0, 0] for i in (0, 17, 255)])
        evaluator.train()
        in_train_mode = evaluator(points, triples)[0]
        evaluator.eval()
    assert together.shape == (256,)
    torch.testing.assert_close(alone, together[[0, 17, 255]], atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(in_train_mode, together, atol=0, rtol=0)
    # and a batch of several clouds scores each cloud as if it were alone
    more = torch.cat([points, torch.randn(3, NET.points, 3, generator=gen)])
    with torch.no_grad():
        torch.testing.assert_close(evaluator(more, triples.expand(4, -1, -1))[0], together, atol=1e-6, rtol=1e-6)


def test_evaluator_has_no_normalisation_layers():
    for module in (KeypointEvaluator(NET), KeypointGenerator("push", NET).cvae):
        kinds = {type(m).__name__ for m in module.modules()}
        assert not any("Norm" in k or "Dropout" in k for k in kinds), kinds
        assert not list(module.buffers())  # no running statistics anywhere


def test_generator_score_does_not_depend_on_the_other_candidates(trained_model):
    cloud = place(tool_cloud(index=3), 1.0, [0.5, 0.0])
    proposals = trained_model.propose(cloud, np.random.default_rng(8), count=256).keypoints
    together = trained_model.score(cloud, proposals, np.random.default_rng(9))
    alone = trained_model.score(cloud, proposals[5:6], np.random.default_rng(9))
    np.testing.assert_allclose(alone, together[5:6], atol=1e-6)


def test_cvae_decodes_the_same_in_train_and_eval_mode(trained_model):
    cvae = trained_model.cvae
    gen = torch.Generator().manual_seed(1)
    points = torch.randn(2, NET.points, 3, generator=gen)
    z = torch.randn(2, NET.latent, generator=gen)
    with torch.no_grad():
        cvae.eval()
        a = cvae.decode(cvae.backbone(points)[1], z)
        cvae.train()
        b = cvae.decode(cvae.backbone(points)[1], z)
        cvae.eval()
    torch.testing.assert_close(a, b, atol=0, rtol=0)
    torch.testing.assert_close(a[:, 6:8].norm(dim=-1), torch.ones(2))  # unit effect direction


# --------------------------------------------------------------------------------- checkpoints

def test_save_load_round_trip(tmp_path, trained_model):
    folder = trained_model.save(tmp_path / "ckpt")
    assert sorted(p.name for p in folder.iterdir()) == ["config.json", "model.safetensors"]
    config = json.loads((folder / "config.json").read_text())
    assert config["format"] == "keto-keypoint-generator" and config["task"] == "push"
    assert config["network"] == NET.to_dict() and config["frame_scale"] == SCALE
    loaded = KeypointGenerator.load(folder)
    assert loaded.task == "push" and loaded.config == NET
    assert loaded.meta["data_hash"] == trained_model.meta["data_hash"]
    assert_same_weights(loaded.state(), trained_model.state())
    cloud = place(tool_cloud(), 0.9, [0.5, 0.1])
    a = trained_model.propose(cloud, np.random.default_rng(5))
    b = loaded.propose(cloud, np.random.default_rng(5))
    np.testing.assert_array_equal(a.keypoints, b.keypoints)
    np.testing.assert_array_equal(a.scores, b.scores)


def _corrupt(folder: Path, case: str, tmp_path: Path) -> Path:
    """Turn a good checkpoint ``folder`` into a broken one of the given kind."""
    from safetensors.torch import load_file, save_file

    config_path, weights_path = folder / "config.json", folder / "model.safetensors"
    config = json.loads(config_path.read_text())
    if case == "missing folder":
        return tmp_path / "nowhere"
    if case == "a file, not a folder":
        path = tmp_path / "file.safetensors"
        path.write_bytes(weights_path.read_bytes())
        return path
    if case == "missing config":
        config_path.unlink()
    elif case == "missing weights":
        weights_path.unlink()
    elif case == "config not JSON":
        config_path.write_text("{ this is not json\n")
    elif case == "config not UTF-8":
        config_path.write_bytes(b"\xff\xfe\x00\x01")
    elif case == "config a list":
        config_path.write_text("[1, 2, 3]")
    elif case == "wrong format":
        config_path.write_text(json.dumps({**config, "format": "pytorch-lightning"}))
    elif case == "wrong format version":
        config_path.write_text(json.dumps({**config, "format_version": 99}))
    elif case == "wrong frame scale":
        config_path.write_text(json.dumps({**config, "frame_scale": 1.0}))
    elif case == "bad network config":
        config_path.write_text(json.dumps({**config, "network": {"widths": [16, 32], "colour": "red"}}))
    elif case == "garbage weights":
        weights_path.write_bytes(b"\x13\x37 definitely not a safetensors file " * 4)
    elif case == "empty weights":
        weights_path.write_bytes(b"")
    elif case == "truncated weights":
        raw = weights_path.read_bytes()
        weights_path.write_bytes(raw[: len(raw) // 2])
    elif case == "wrong shape":
        other = KeypointGenerator("push", NetConfig(**{**NET.__dict__, "widths": (16, 48)}))
        other.save(tmp_path / "other")
        shutil.copy(tmp_path / "other" / "model.safetensors", weights_path)
    elif case == "other layers":
        other = KeypointGenerator("push", NetConfig(**{**NET.__dict__, "widths": (16, 32, 32)}))
        other.save(tmp_path / "other")
        shutil.copy(tmp_path / "other" / "model.safetensors", weights_path)
    elif case in ("NaN weights", "infinite weights"):
        tensors = load_file(str(weights_path))
        key = sorted(k for k in tensors if k.startswith("evaluator."))[0]
        tensors[key] = tensors[key].clone()
        tensors[key].view(-1)[0] = float("nan") if case == "NaN weights" else float("inf")
        save_file(tensors, str(weights_path))
    else:  # pragma: no cover
        raise AssertionError(case)
    return folder


CORRUPTIONS = {
    "missing folder": "not a folder", "a file, not a folder": "not a folder",
    "missing config": "config.json is missing", "missing weights": "model.safetensors is missing",
    "config not JSON": "not valid JSON", "config not UTF-8": "not valid JSON",
    "config a list": "not a keto keypoint generator", "wrong format": "not a keto keypoint generator",
    "wrong format version": "format version", "wrong frame scale": "frame scale",
    "bad network config": "bad network config", "garbage weights": "unreadable weights",
    "empty weights": "unreadable weights", "truncated weights": "unreadable weights",
    "wrong shape": "has shape", "other layers": "tensors do not match", "NaN weights": "NaN or infinite",
    "infinite weights": "NaN or infinite",
}


@pytest.mark.parametrize("case", list(CORRUPTIONS))
def test_load_rejects_broken_checkpoints(tmp_path, trained_model, case):
    folder = _corrupt(trained_model.save(tmp_path / "ckpt"), case, tmp_path)
    with pytest.raises(KetoError) as excinfo:
        KeypointGenerator.load(folder, task="push")
    message = str(excinfo.value)
    assert "\n" not in message and CORRUPTIONS[case] in message, message


def test_load_rejects_a_model_of_another_task(tmp_path, trained_model):
    folder = trained_model.save(tmp_path / "ckpt")
    with pytest.raises(KetoError) as excinfo:
        KeypointGenerator.load(folder, task="reach")
    assert "\n" not in str(excinfo.value) and "'push'" in str(excinfo.value) and "'reach'" in str(excinfo.value)
    assert KeypointGenerator.load(folder, task="push").task == "push"


@pytest.mark.parametrize("network", [{"latent": -1}, {"widths": []}, {"widths": [16.5, 32]}, {"hidden": "32"}],
                         ids=["negative-latent", "no-widths", "float-width", "string-hidden"])
def test_load_rejects_impossible_network_configs(tmp_path, trained_model, network):
    folder = trained_model.save(tmp_path / "ckpt")
    config = json.loads((folder / "config.json").read_text())
    config["network"].update(network)
    (folder / "config.json").write_text(json.dumps(config))
    with pytest.raises(KetoError):
        KeypointGenerator.load(folder, task="push")


@pytest.mark.parametrize("case", ["missing folder", "garbage weights", "wrong task"])
def test_cli_evaluate_rejects_a_bad_checkpoint(tmp_path, capsys, trained_model, case):
    from keto.cli import main

    folder = trained_model.save(tmp_path / "ckpt")
    task = "push"
    if case == "wrong task":
        task = "reach"
    else:
        folder = _corrupt(folder, case, tmp_path)
    code = main(["evaluate", "--policy", "keto", "--checkpoint", str(folder), "--task", task,
                 "--episodes", "1", "--quiet"])
    assert code == 2
    line = one_error_line(capsys)
    assert str(folder) in line


# ------------------------------------------------------------------------------------ training

def test_training_is_deterministic(tmp_path, data):
    a = Trainer(train_config(15, eval_every=100), data, tmp_path / "a")
    a.run(progress=False)
    b = Trainer(train_config(15, eval_every=100), data, tmp_path / "b")
    b.run(progress=False)
    assert a.iteration == b.iteration == 15
    assert_same_weights(a.model.state(), b.model.state())
    assert (tmp_path / "a" / "model.safetensors").read_bytes() == (tmp_path / "b" / "model.safetensors").read_bytes()
    c = Trainer(train_config(15, eval_every=100, seed=4), data, tmp_path / "c")
    c.run(progress=False)
    assert any(not torch.equal(v, c.model.state()[k]) for k, v in a.model.state().items())


@pytest.fixture(scope="module")
def resume_runs(tmp_path_factory, data):
    """A straight 20-iteration run and a 10-iteration run resumed to 20."""
    root = tmp_path_factory.mktemp("resume")
    straight = Trainer(train_config(20), data, root / "straight")
    straight.run(progress=False)
    first = Trainer(train_config(10), data, root / "resumed")
    first.run(progress=False)
    at_ten = json.loads((root / "resumed" / "train_state.json").read_text())
    resumed = Trainer(train_config(20), data, root / "resumed")
    resumed.run(progress=False, resume=True)
    return straight, resumed, at_ten, root


def test_resume_continues_the_run(resume_runs):
    straight, resumed, at_ten, root = resume_runs
    assert at_ten["iteration"] == 10 and resumed.iteration == straight.iteration == 20
    assert set(at_ten["steps"].values()) == {10}  # Adam's step counters were saved at 10 ...
    state = json.loads((root / "resumed" / "train_state.json").read_text())
    assert set(state["steps"].values()) == {20}  # ... and carried on from there
    assert state["numpy_rng"] == json.loads((root / "straight" / "train_state.json").read_text())["numpy_rng"]
    assert json.loads((root / "resumed" / "config.json").read_text())["iterations_done"] == 20
    # the evaluator draws all its randomness from the saved generators: identical after resuming
    a, b = straight.model.state(), resumed.model.state()
    assert_same_weights({k: v for k, v in a.items() if k.startswith("evaluator.")},
                        {k: v for k, v in b.items() if k.startswith("evaluator.")})


def test_resume_gives_the_same_weights_as_a_straight_run(resume_runs):
    straight, resumed, _, _ = resume_runs
    assert_same_weights(straight.model.state(), resumed.model.state())


def test_metrics_csv(resume_runs):
    _, _, _, root = resume_runs
    for name in ("straight", "resumed"):
        lines = (root / name / "metrics.csv").read_text().splitlines()
        header = lines[0].split(",")
        assert header[:2] == ["iteration", "seconds"] and "evaluator_loss" in header and "val_evaluator_auc" in header
        rows = [dict(zip(header, line.split(","), strict=True)) for line in lines[1:]]
        assert [int(r["iteration"]) for r in rows] == [10, 20]  # resuming appends, one header
        assert all(np.isfinite(float(r["cvae_loss"])) and np.isfinite(float(r["evaluator_loss"])) for r in rows)


def test_resume_refuses_other_data(tmp_path, data):
    out = tmp_path / "run"
    Trainer(train_config(10), data, out).run(progress=False)
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    other = TrialData.from_arrays(*synthetic_trials(12, seed=9))
    assert other.digest != data.digest
    with pytest.raises(KetoError) as excinfo:
        Trainer(train_config(20), other, out).run(progress=False, resume=True)
    assert "\n" not in str(excinfo.value) and "other data" in str(excinfo.value)
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before
    with pytest.raises(KetoError) as excinfo:
        Trainer(train_config(20), data, tmp_path / "empty").run(progress=False, resume=True)
    assert "\n" not in str(excinfo.value)
    with pytest.raises(KetoError):  # another architecture
        Trainer(train_config(20, network=NetConfig(**{**NET.__dict__, "hidden": 16})), data, out).run(
            progress=False, resume=True)


def test_trainer_needs_a_success(data):
    points, keypoints, success = synthetic_trials(4, seed=2)
    with pytest.raises(KetoError):
        Trainer(train_config(5), TrialData.from_arrays(points, keypoints, np.zeros(4, bool)), Path("unused"))


def test_trial_data_drops_unlabelled_trials():
    points, keypoints, success = synthetic_trials(6, seed=1)
    keypoints[1] = np.nan
    failure = np.array([None, "grasp_failed", "error", None, "task_failed", "no_action"], dtype=object)
    d = TrialData.from_arrays(points, keypoints, success, failure)
    assert len(d) == 3  # the NaN keypoints, the error and the no_action are dropped
    with pytest.raises(KetoError):
        TrialData.from_arrays(points[:, :, :2], keypoints, success)


def test_warm_start(tmp_path, data, trained_run):
    trainer = Trainer(train_config(40), data, tmp_path / "next")
    trainer.warm_start(trained_run)
    assert trainer.iteration == 30
    assert_same_weights(trainer.model.state(), KeypointGenerator.load(trained_run).state())
    other = Trainer(train_config(40, network=NetConfig(**{**NET.__dict__, "hidden": 16})), data, tmp_path / "x")
    with pytest.raises(KetoError):
        other.warm_start(trained_run)


def _pairwise_auc(labels, scores) -> float:
    pos, neg = scores[labels], scores[~labels]
    return float(np.mean([(p > n) + 0.5 * (p == n) for p in pos for n in neg]))


def test_roc_auc():
    lab = np.array([True, True, False, False])
    assert roc_auc(lab, np.array([0.9, 0.8, 0.2, 0.1])) == 1.0
    assert roc_auc(lab, np.array([0.1, 0.2, 0.8, 0.9])) == 0.0
    assert roc_auc(lab, np.full(4, 0.5)) == 0.5
    # by hand: pairs (0.9>0.2) (0.9>0.6) (0.4>0.2) (0.4<0.6) -> 3 of 4
    assert roc_auc(np.array([True, False, True, False]), np.array([0.9, 0.2, 0.4, 0.6])) == 0.75
    # with a tie between classes: (0.8>0.5) (0.8>0.1) (0.5=0.5 half) (0.5>0.1) -> 3.5 of 4
    assert roc_auc(lab, np.array([0.8, 0.5, 0.5, 0.1])) == 0.875
    # one positive ranked second of five: beats 3 of 4 negatives
    assert roc_auc(np.array([False, True, False, False, False]), np.array([5.0, 4.0, 3.0, 2.0, 1.0])) == 0.75
    assert np.isnan(roc_auc(np.ones(3, bool), np.array([0.1, 0.2, 0.3])))
    assert np.isnan(roc_auc(np.zeros(3, bool), np.array([0.1, 0.2, 0.3])))
    rng = np.random.default_rng(0)
    for _ in range(5):
        labels, scores = rng.random(30) < 0.4, rng.integers(0, 6, 30).astype(float)  # many ties
        assert roc_auc(labels, scores) == pytest.approx(_pairwise_auc(labels, scores))


# -------------------------------------------------------------------------------- KETO policy

def test_keto_policy_picks_the_best_or_explores(trained_model):
    from keto.policies.learned import KetoPolicy

    cloud = place(tool_cloud(index=4), 0.3, [0.5, 0.0]).astype(np.float32)
    ranked = trained_model.propose(cloud, np.random.default_rng(21)).keypoints
    greedy = KetoPolicy("push", trained_model).keypoints({"points": cloud}, np.random.default_rng(21))
    np.testing.assert_array_equal(greedy.grasp, ranked[0][0])
    np.testing.assert_array_equal(greedy.function, ranked[0][1])
    for seed in range(3):
        explored = KetoPolicy("push", trained_model, explore=1.0).keypoints({"points": cloud},
                                                                            np.random.default_rng(seed))
        top = trained_model.propose(cloud, np.random.default_rng(seed)).keypoints[:128]
        assert any(np.array_equal(explored.function, k[1]) for k in top)
        assert all(np.all(np.isfinite(x)) for x in (explored.grasp, explored.function, explored.effect))
        assert np.isfinite(explored.grasp_yaw)
    with pytest.raises(ValueError):
        KetoPolicy("push", trained_model).keypoints({"points": np.full((64, 3), np.nan)}, np.random.default_rng(0))


def test_keto_policy_in_the_simulator(trained_run):
    from keto.env import FAILURES, KetoEnv
    from keto.evaluation import EvalConfig, policy_rng, run
    from keto.policies.learned import KetoPolicy

    result = run(EvalConfig(task="push", policy="keto", checkpoint=str(trained_run), episodes=2, workers=1),
                 progress=False)
    assert result["episodes"] == 2 and len(result["records"]) == 2
    for record in result["records"]:
        assert (record["success"] and record["failure"] is None) or record["failure"] in FAILURES, record
        assert record["failure"] != "error", record.get("detail")

    env = KetoEnv("push", "test/hammer")
    try:
        obs, _ = env.reset(seed=0, options={"tool_index": 0})
        kp = KetoPolicy("push", trained_run).keypoints(obs, policy_rng(0))
    finally:
        env.close()
    assert kp.as_array().shape == (3, 3) and np.all(np.isfinite(kp.as_array())) and np.isfinite(kp.grasp_yaw)
    assert np.linalg.norm(kp.effect - kp.function) == pytest.approx(0.05)


# ---------------------------------------------------------------------------------------- CLI

def test_ci_smoke_collect_train_resume_evaluate(tmp_path, capsys, monkeypatch):
    """The whole pipeline through the command line at toy scale."""
    from keto.cli import main

    monkeypatch.setattr(torch, "set_num_threads", lambda n: None)  # keep training on one thread here
    data, run_dir, out = tmp_path / "D", tmp_path / "R", tmp_path / "result.json"
    code = main(["collect", "--task", "push", "--policy", "heuristic", "--tools", "train/hammer",
                 "--episodes", "6", "--workers", "1", "--out", str(data), "--quiet"])
    assert code == 0, capsys.readouterr().err
    capsys.readouterr()

    code = main(["train", "--task", "push", "--data", str(data), "--out", str(run_dir), "--iterations", "20",
                 "--quiet"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "trained push for 20 iterations on 6 trials" in captured.out
    assert json.loads((run_dir / "config.json").read_text())["iterations_done"] == 20

    code = main(["train", "--task", "push", "--data", str(data), "--out", str(run_dir), "--iterations", "30",
                 "--resume", "--quiet"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "for 30 iterations" in captured.out
    assert json.loads((run_dir / "config.json").read_text())["iterations_done"] == 30
    rows = (run_dir / "metrics.csv").read_text().splitlines()
    assert rows[0].startswith("iteration,") and [r.split(",")[0] for r in rows[1:]] == ["20", "30"]

    code = main(["evaluate", "--task", "push", "--policy", "keto", "--checkpoint", str(run_dir), "--episodes", "2",
                 "--json", str(out), "--quiet"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert captured.out.startswith("push / keto / test/hammer: ")
    result = json.loads(out.read_text())
    assert result["policy"] == "keto" and result["episodes"] == 2 and len(result["records"]) == 2
    assert result["config"]["checkpoint"] == str(run_dir)


def test_cli_train_errors(tmp_path, capsys, trained_run):
    from keto.cli import main

    code = main(["train", "--task", "push", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "R"),
                 "--iterations", "5", "--quiet"])
    assert code == 2 and "missing" in one_error_line(capsys)
    assert not (tmp_path / "R").exists()

    before = (trained_run / "model.safetensors").read_bytes()
    code = main(["train", "--task", "push", "--data", str(tmp_path), "--out", str(trained_run), "--iterations", "5",
                 "--quiet"])
    assert code == 2 and "--resume" in one_error_line(capsys)
    assert (trained_run / "model.safetensors").read_bytes() == before

    code = main(["train", "--task", "push", "--data", str(tmp_path), "--out", str(tmp_path / "R"), "--resume",
                 "--quiet"])
    assert code == 2 and "no training run" in one_error_line(capsys)

    code = main(["train", "--task", "nope", "--data", str(tmp_path), "--out", str(tmp_path / "R"), "--quiet"])
    assert code == 2 and "unknown task" in one_error_line(capsys)

    empty = tmp_path / "empty-dataset"
    empty.mkdir()
    code = main(["train", "--task", "push", "--data", str(empty), "--out", str(tmp_path / "R"), "--quiet"])
    assert code == 2
    one_error_line(capsys)
