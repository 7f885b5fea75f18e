"""The End-to-End baseline: relative action representation, checkpoints, training, policy.

Toy scale throughout (tiny networks, a few iterations, synthetic trials) on one CPU thread; only
the policy test uses the simulator.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from keto.errors import KetoError
from keto.models.action_net import ACTION, ActionData, ActionGenerator, ActionTrainer, action_to_relative, relative_to_action
from keto.models.frame import CanonicalFrame
from keto.models.networks import NetConfig
from keto.policies.base import KeypointPolicy, Policy
from keto.policies.end_to_end import EndToEndPolicy
from keto.training import TrainConfig

torch.set_num_threads(1)

NET = NetConfig(widths=(16, 32), latent=2, hidden=32, neighbours=8, points=64)


def place(points: np.ndarray, yaw: float, t) -> np.ndarray:
    """Planar rigid motion of (..., 3) points: xy -> R(yaw) xy + t, z unchanged."""
    c, s = np.cos(yaw), np.sin(yaw)
    out = np.array(points, dtype=np.float64, copy=True)
    out[..., :2] = out[..., :2] @ np.array([[c, s], [-s, c]]) + np.asarray(t, dtype=np.float64)
    return out


def place_action(action: np.ndarray, yaw: float, t) -> np.ndarray:
    out = np.array(action, dtype=np.float64, copy=True)
    out[..., 0:3] = place(action[..., 0:3], yaw, t)
    out[..., 4:6] = place(np.concatenate([action[..., 4:6], np.zeros(action.shape[:-1] + (1,))], -1), yaw, t)[..., :2]
    out[..., 3] += yaw
    out[..., 6] += yaw
    return out


def t_cloud(rng: np.random.Generator, n: int = 300) -> np.ndarray:
    """A flat T: a long thin handle along x and a cross bar at its +x end (a clear skew)."""
    k = n // 3
    handle = np.column_stack([rng.uniform(-0.12, 0.08, n - k), rng.uniform(-0.01, 0.01, n - k),
                              rng.uniform(0.0, 0.03, n - k)])
    bar = np.column_stack([rng.uniform(0.08, 0.11, k), rng.uniform(-0.06, 0.06, k), rng.uniform(0.0, 0.03, k)])
    return np.concatenate([handle, bar]) + np.array([0.45, -0.2, 0.0])


def random_actions(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.column_stack([rng.uniform(0.3, 0.6, n), rng.uniform(-0.3, 0.1, n), rng.uniform(0.0, 0.05, n),
                            rng.uniform(-np.pi, np.pi, n), rng.uniform(0.3, 0.7, n), rng.uniform(-0.4, 0.4, n),
                            rng.uniform(-np.pi, np.pi, n)])


TARGET = np.array([0.55, 0.1, 0.02])
RECEIVER = np.array([0.60, 0.18, 0.02])


# --------------------------------------------------------------------------- representation

def test_round_trip_is_exact():
    rng = np.random.default_rng(0)
    frame = CanonicalFrame.of(t_cloud(rng))
    actions = random_actions(rng, 200)
    rel = action_to_relative(frame, actions, TARGET, RECEIVER)
    assert rel.shape == (200, ACTION)
    np.testing.assert_allclose(np.linalg.norm(rel[:, 3:5], axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(rel[:, 7:9], axis=1), 1.0, atol=1e-12)
    back = relative_to_action(frame, rel, TARGET, RECEIVER)
    np.testing.assert_allclose(back, actions, rtol=0, atol=1e-12)
    # yaws outside (-pi, pi] come back as the same angle, wrapped
    wide = actions.copy()
    wide[:, [3, 6]] += 2 * np.pi
    back = relative_to_action(frame, action_to_relative(frame, wide, TARGET, RECEIVER), TARGET, RECEIVER)
    np.testing.assert_allclose(back, actions, rtol=0, atol=1e-12)


@pytest.mark.parametrize("yaw, t", [(0.7, (0.05, -0.1)), (np.pi, (0.0, 0.2)), (-2.3, (-0.1, 0.03))])
def test_relative_action_is_invariant_to_a_rigid_motion(yaw, t):
    rng = np.random.default_rng(1)
    cloud, actions = t_cloud(rng), random_actions(rng, 20)
    rel = action_to_relative(CanonicalFrame.of(cloud), actions, TARGET, RECEIVER)
    moved_cloud = place(cloud, yaw, t)
    moved = action_to_relative(CanonicalFrame.of(moved_cloud), place_action(actions, yaw, t),
                               place(TARGET, yaw, t), place(RECEIVER, yaw, t))
    np.testing.assert_allclose(moved, rel, rtol=0, atol=1e-9)
    # the tool alone moved (task fixed): the tool-relative half is unchanged, and a shifted/turned
    # grasp keeps the same final pose relative to the target
    alone = actions.copy()
    alone[:, 0:4] = place_action(actions, yaw, t)[:, 0:4]
    tool_only = action_to_relative(CanonicalFrame.of(moved_cloud), alone, TARGET, RECEIVER)
    np.testing.assert_allclose(tool_only, rel, rtol=0, atol=1e-9)


# -------------------------------------------------------------------------------- checkpoints

def test_save_load_round_trip(tmp_path):
    torch.manual_seed(0)
    model = ActionGenerator("push", NET, {"data_hash": "abc"})
    model.save(tmp_path / "ckpt")
    loaded = ActionGenerator.load(tmp_path / "ckpt", "push")
    assert loaded.config == NET and loaded.meta["data_hash"] == "abc"
    for key, value in model.state().items():
        assert torch.equal(value, loaded.state()[key]), key
    cloud = t_cloud(np.random.default_rng(2))
    a = model.propose(cloud, TARGET, RECEIVER, np.random.default_rng(3), 16)
    b = loaded.propose(cloud, TARGET, RECEIVER, np.random.default_rng(3), 16)
    np.testing.assert_array_equal(a.actions, b.actions)
    assert a.actions.shape == (16, 7) and np.all(np.diff(a.scores) <= 0)
    np.testing.assert_allclose(model.score(cloud, a.actions, TARGET, RECEIVER, np.random.default_rng(3)),
                               a.scores, atol=1e-5)


def _check_one_line(folder, match, task=None):
    with pytest.raises(KetoError, match=match) as info:
        ActionGenerator.load(folder, task)
    assert "\n" not in str(info.value)


def test_broken_checkpoints_are_rejected_in_one_line(tmp_path):
    good = ActionGenerator("push", NET).save(tmp_path / "good")
    _check_one_line(tmp_path / "none", "not a folder")
    _check_one_line(good, "for task 'push', not 'hammer'", "hammer")
    config = json.loads((good / "config.json").read_text())

    def variant(name, edit=None, weights=None, text=None):
        folder = tmp_path / name
        folder.mkdir()
        c = dict(config)
        if edit:
            edit(c)
        (folder / "config.json").write_text(text if text is not None else json.dumps(c))
        (folder / "model.safetensors").write_bytes(weights if weights is not None
                                                   else (good / "model.safetensors").read_bytes())
        return folder

    _check_one_line(variant("json", text="{not json"), "not valid JSON")
    _check_one_line(variant("format", lambda c: c.update(format="keto-keypoint-generator")),
                    "not a keto action generator")
    _check_one_line(variant("version", lambda c: c.update(format_version=9)), "format version")
    _check_one_line(variant("network", lambda c: c.update(network={**c["network"], "widths": [16, 64]})),
                    "has shape")
    _check_one_line(variant("bad-net", lambda c: c.update(network={**c["network"], "latent": 0})),
                    "bad network config")
    _check_one_line(variant("weights", weights=b"garbage"), "unreadable weights")
    (tmp_path / "missing").mkdir()
    (tmp_path / "missing" / "config.json").write_text(json.dumps(config))
    _check_one_line(tmp_path / "missing", "model.safetensors is missing")


# ----------------------------------------------------------------------------------- training

def synthetic(n: int = 24, seed: int = 0):
    rng = np.random.default_rng(seed)
    points = np.stack([place(t_cloud(rng, 128), rng.uniform(-np.pi, np.pi), rng.uniform(-0.05, 0.05, 2))
                       for _ in range(n)])
    action = random_actions(rng, n)
    target = np.tile(TARGET, (n, 1))
    receiver = np.tile(RECEIVER, (n, 1))
    success = rng.random(n) < 0.5
    return points, action, target, receiver, success


def train(tmp_path, name, seed=0):
    data = ActionData.from_arrays(*synthetic())
    config = TrainConfig(task="push", iterations=20, batch=8, seed=seed, threads=1, network=NET)
    trainer = ActionTrainer(config, data, tmp_path / name)
    return trainer.run(progress=False), ActionGenerator.load(tmp_path / name, "push")


def test_resumed_training_matches_a_straight_run(tmp_path):
    data = ActionData.from_arrays(*synthetic())

    def config(iterations):
        return TrainConfig(task="push", iterations=iterations, batch=8, threads=1, network=NET, eval_every=5)

    straight = ActionTrainer(config(20), data, tmp_path / "straight")
    straight.run(progress=False)
    ActionTrainer(config(10), data, tmp_path / "resumed").run(progress=False)
    resumed = ActionTrainer(config(20), data, tmp_path / "resumed")
    resumed.run(progress=False, resume=True)
    assert resumed.iteration == 20
    for key, value in straight.model.state().items():
        assert torch.equal(value, resumed.model.state()[key]), key
    rows = (tmp_path / "resumed" / "metrics.csv").read_text().splitlines()
    assert [int(r.split(",")[0]) for r in rows[1:]] == [5, 10, 15, 20]  # one header, appended on resume
    other = ActionData.from_arrays(*synthetic(seed=4))
    with pytest.raises(KetoError, match="other data"):
        ActionTrainer(config(30), other, tmp_path / "resumed").run(progress=False, resume=True)


def test_tiny_training_is_deterministic(tmp_path):
    m1, a = train(tmp_path, "a")
    m2, b = train(tmp_path, "b")
    assert m1 == m2 and all(np.isfinite(v) for v in m1.values())
    for key, value in a.state().items():
        assert torch.equal(value, b.state()[key]), key
    assert a.meta["iterations_done"] == 20
    _, c = train(tmp_path, "c", seed=1)
    assert not all(torch.equal(v, c.state()[k]) for k, v in a.state().items())


def test_training_data_is_validated():
    points, action, target, receiver, success = synthetic(6)
    with pytest.raises(KetoError, match="wrong shapes"):
        ActionData.from_arrays(points, action[:, :4], target, receiver, success)
    action[0] = np.nan
    data = ActionData.from_arrays(points, action, target, receiver, success,
                                  failure=np.array(["", "error", "", "", "", ""]))
    assert len(data) == 4 and data.actions.shape == (4, ACTION)
    with pytest.raises(KetoError, match="successful trial"):
        ActionTrainer(TrainConfig(network=NET), ActionData.from_arrays(points, action, target, receiver,
                                                                        np.zeros(6, bool)))


# ------------------------------------------------------------------------------------- policy

def test_policy_acts_in_the_env(tmp_path):
    from keto.env import KetoEnv

    assert issubclass(EndToEndPolicy, Policy) and not issubclass(EndToEndPolicy, KeypointPolicy)
    torch.manual_seed(0)
    folder = ActionGenerator("push", NET).save(tmp_path / "e2e")
    policy = EndToEndPolicy("push", folder)
    assert policy.name == "end-to-end"
    env = KetoEnv("push", "test/hammer")
    try:
        obs, _ = env.reset(seed=0)
        action = policy.act(obs, np.random.default_rng(0))
        assert action.shape == (7,) and np.all(np.isfinite(action))
        np.testing.assert_array_equal(action, policy.act(obs, np.random.default_rng(0)))
        _, reward, terminated, _, info = env.step(action)
        assert terminated and reward in (0.0, 1.0)
        assert "failure" in info and "success" in info
    finally:
        env.close()
    with pytest.raises(KetoError, match="not 'hammer'"):
        EndToEndPolicy("hammer", folder)
