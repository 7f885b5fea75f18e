"""The Template baseline: Chamfer matching with a yaw search, keypoint transfer, the library file.

Synthetic hammer-like clouds (a handle and a head, flat top surfaces) stand in for tools, so
everything but the last test runs without the simulator; that one runs a single push episode.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from keto.errors import KetoError
from keto.policies.template import Match, TemplateLibrary, TemplateMatcher, TemplatePolicy, chamfer

KP = np.array([[0.05, 0.0, 0.02], [0.20, 0.05, 0.035], [0.25, 0.05, 0.035]])  # grasp, function, effect
GRASP_YAW = 0.1
#: (handle length, head length, head offset): the target shape first, then three decoys
VARIANTS = [(0.20, 0.10, 0.02), (0.16, 0.10, 0.0), (0.24, 0.08, 0.03), (0.20, 0.14, -0.02)]
TARGET_YAW = np.radians(20)
TARGET_AT = (0.5, 0.1)


def tool_cloud(handle: float, head: float, offset: float, rng: np.random.Generator, n: int = 1024) -> np.ndarray:
    """A T-ish tool in its own frame: handle along +x from the origin, head across its end."""
    k = int(n * handle / (handle + head))
    stick = np.c_[rng.uniform(0, handle, k), rng.uniform(-0.0125, 0.0125, k), np.full(k, 0.02)]
    m = n - k
    block = np.c_[rng.uniform(handle - 0.015, handle + 0.015, m), rng.uniform(-head / 2, head / 2, m) + offset,
                  np.full(m, 0.035)]
    return np.r_[stick, block]


def place(points: np.ndarray, yaw: float, at) -> np.ndarray:
    """Turn (..., 3) points by ``yaw`` about the origin, then move them by ``at`` (x, y)."""
    c, s = np.cos(yaw), np.sin(yaw)
    out = np.array(points, dtype=np.float64, copy=True)
    out[..., :2] = out[..., :2] @ np.array([[c, -s], [s, c]]).T + np.asarray(at)
    return out


def wrap(angle: float) -> float:
    return float((angle + np.pi) % (2 * np.pi) - np.pi)


@pytest.fixture(scope="module")
def trials():
    """Template 0: the target shape at 20 degrees; then every decoy shape at 20 + 45k degrees."""
    rng = np.random.default_rng(1)
    clouds = [place(tool_cloud(*VARIANTS[0], rng), TARGET_YAW, TARGET_AT)]
    kps = [place(KP, TARGET_YAW, TARGET_AT)]
    yaws = [GRASP_YAW + TARGET_YAW]
    for variant in VARIANTS[1:]:
        shape = tool_cloud(*variant, rng)
        for j in range(8):
            yaw = TARGET_YAW + j * np.pi / 4
            clouds.append(place(shape, yaw, (0.5, 0.0)))
            kps.append(place(KP, yaw, (0.5, 0.0)))
            yaws.append(GRASP_YAW + yaw)
    return np.array(clouds, dtype=np.float32), np.array(kps), np.array(yaws)


@pytest.fixture(scope="module")
def library(trials):
    points, kps, yaws = trials
    return TemplateLibrary.from_arrays(points, kps, np.ones(len(points), bool), grasp_yaw=yaws,
                                       tools=[f"tool-{i}" for i in range(len(points))], meta={"task": "hammer"})


@pytest.fixture(scope="module")
def policy(library):
    return TemplatePolicy("hammer", library)


def moved_target(trials, phi: float, at=(0.42, -0.07)):
    """The target template's own cloud and keypoints turned by ``phi`` about its centroid and moved to ``at``."""
    points, kps, _ = trials
    centre = points[0].astype(np.float64).mean(axis=0)
    shift = np.array([centre[0], centre[1], 0.0])
    return place(points[0] - shift, phi, at), place(kps[0] - shift, phi, at)


# ------------------------------------------------------------------------------------ chamfer

def test_chamfer_symmetric_and_zero_for_identical():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(200, 3)), rng.normal(size=(150, 3)) + 0.3
    assert chamfer(a, a) == 0.0
    assert chamfer(a, b) == pytest.approx(chamfer(b, a), rel=1e-12)
    assert chamfer(a, b) > 0.1
    assert chamfer(a, a + [0.01, 0, 0]) == pytest.approx(0.01, rel=0.5)
    with pytest.raises(ValueError):
        chamfer(a, np.zeros((0, 3)))


# --------------------------------------------------------------------------- matching, transfer

@pytest.mark.parametrize("phi_deg", [7, 37, 90, 180, -135])
def test_rotated_copy_finds_its_template_and_moves_its_keypoints(policy, trials, phi_deg):
    phi = np.radians(phi_deg)
    query, want = moved_target(trials, phi)
    kp = policy.keypoints({"points": query.astype(np.float32)}, np.random.default_rng(0))
    match = policy.last_match
    assert match.index == 0 and not match.mirrored
    assert abs(np.degrees(wrap(match.yaw - phi))) < 1.0
    assert np.abs(kp.as_array() - want).max() < 0.003
    assert abs(np.degrees(wrap(kp.grasp_yaw - (GRASP_YAW + TARGET_YAW + phi)))) < 1.0
    assert match.distance < 0.004


@pytest.mark.parametrize("phi_deg", [90, 180, -135])
def test_without_yaw_search_large_rotations_pick_a_wrong_template(library, trials, phi_deg):
    """The authors' centroid-only matcher: a decoy that happens to lie at the query's angle wins."""
    query, _ = moved_target(trials, np.radians(phi_deg))
    plain = TemplateMatcher(library, search_yaw=False)
    match = plain.match(query)
    assert match.index != 0 and match.yaw == 0.0
    assert TemplateMatcher(library).match(query).index == 0


def test_small_rotation_is_matched_even_without_search(library, trials):
    query, _ = moved_target(trials, np.radians(2))
    assert TemplateMatcher(library, search_yaw=False).match(query).index == 0


def test_mirror_search_matches_a_mirrored_tool(library, trials):
    points, kps, _ = trials
    centre = points[0].astype(np.float64).mean(axis=0)
    flip = np.array([1.0, -1.0, 1.0])
    # mirror the target tool in its own frame (across its handle), then lay it down at 60 degrees
    local = place(points[0] - [centre[0], centre[1], 0], -TARGET_YAW, (0, 0)) * flip
    query = place(local, np.radians(60), (0.4, 0.05))
    match = TemplateMatcher(library, mirror=True).match(query)
    assert match.index == 0 and match.mirrored
    want = place(place(kps[0] - [centre[0], centre[1], 0], -TARGET_YAW, (0, 0)) * flip, np.radians(60), (0.4, 0.05))
    assert np.abs(match.apply(kps[0]) - want).max() < 0.003
    assert not TemplateMatcher(library).match(query).mirrored


def test_match_is_deterministic_and_ignores_the_rng(policy, trials):
    query, _ = moved_target(trials, 1.0)
    obs = {"points": query.astype(np.float32)}
    a = policy.keypoints(obs, np.random.default_rng(1)).as_array()
    b = policy.keypoints(obs, np.random.default_rng(2)).as_array()
    assert np.array_equal(a, b)


def test_explore_copies_one_of_the_better_half_of_the_nearest_templates(library, trials):
    from keto.policies.template import RERANK

    query, _ = moved_target(trials, 1.0)
    obs = {"points": query.astype(np.float32)}
    ranked = TemplateMatcher(library).ranked(query)
    assert len(ranked) == RERANK and ranked[0].index == TemplateMatcher(library).match(query).index == 0
    assert [m.distance for m in ranked] == sorted(m.distance for m in ranked)
    explorer = TemplatePolicy("hammer", library, explore=1.0)
    picked = set()
    for seed in range(12):
        explorer.keypoints(obs, np.random.default_rng(seed))
        picked.add(explorer.last_match.index)
    assert picked <= {m.index for m in ranked[:RERANK // 2]} and len(picked) > 1
    # without exploration the policy's generator is not drawn from: episodes stay as they were
    rng = np.random.default_rng(5)
    TemplatePolicy("hammer", library).keypoints(obs, rng)
    assert rng.random() == np.random.default_rng(5).random()


def test_match_transform_round_trip():
    m = Match(0, 0.7, True, 0.0, np.array([0.1, 0.2]), np.array([0.5, -0.1]))
    p = np.array([[0.3, 0.25, 0.02], [0.1, 0.2, 0.0]])
    out = m.apply(p)
    assert np.allclose(out[1], [0.5, -0.1, 0.0]) and np.allclose(out[:, 2], p[:, 2])
    assert np.linalg.norm(out[0, :2] - m.target) == pytest.approx(np.linalg.norm(p[0, :2] - m.source))
    assert m.apply_yaw(0.2) == pytest.approx(0.5)


# ------------------------------------------------------------------------------------ library

def test_library_keeps_only_successes_and_is_deterministic(trials):
    points, kps, yaws = trials
    success = np.zeros(len(points), bool)
    success[[0, 3, 5, 8, 13]] = True
    tools = [f"tool-{i}" for i in range(len(points))]
    lib = TemplateLibrary.from_arrays(points, kps, success, tools=tools)
    assert lib.tools.tolist() == ["tool-0", "tool-3", "tool-5", "tool-8", "tool-13"]
    assert lib.points.shape == (5, 256, 3) and lib.points.dtype == np.float32
    assert np.allclose(lib.centroids[0], points[0].astype(np.float64).mean(axis=0))
    assert np.array_equal(lib.keypoints, kps[success])
    assert lib.meta["successes"] == 5 and lib.meta["trials"] == len(points)
    one = TemplateLibrary.from_arrays(points, kps, success, tools=tools, max_templates=3, rng=np.random.default_rng(4))
    two = TemplateLibrary.from_arrays(points, kps, success, tools=tools, max_templates=3, rng=np.random.default_rng(4))
    assert len(one) == 3 and one.digest == two.digest and np.array_equal(one.points, two.points)
    assert set(one.tools.tolist()) <= set(lib.tools.tolist())
    # without a grasp yaw the handle's axis stands in for it
    assert abs(np.sin(lib.grasp_yaw[0] - TARGET_YAW)) < 0.1


def test_library_save_load_round_trip(library, trials, tmp_path):
    path = library.save(tmp_path / "lib" / "hammer-templates.npz")
    assert path.exists() and not list(path.parent.glob("*.tmp"))
    with np.load(path, allow_pickle=False) as data:  # plain arrays only
        assert json.loads(str(data["meta"]))["task"] == "hammer"
    back = TemplateLibrary.load(path)
    for name in ("points", "centroids", "keypoints", "grasp_yaw", "tools"):
        assert np.array_equal(getattr(back, name), getattr(library, name)), name
    assert back.meta == library.meta and back.digest == library.digest
    query, _ = moved_target(trials, 0.9)
    a, b = TemplatePolicy("hammer", path), TemplatePolicy("hammer", library)
    assert a.version == b.version
    assert a.match(query).index == b.match(query).index == 0
    # a library made directly (no metadata given) round-trips too
    direct = TemplateLibrary(library.points[:2], library.centroids[:2], library.keypoints[:2], library.grasp_yaw[:2],
                             library.tools[:2])
    again = TemplateLibrary.load(direct.save(tmp_path / "direct.npz"))
    assert again.meta == direct.meta and again.digest == direct.digest


def test_library_from_datasets(trials, tmp_path):
    from keto.data.schema import Schema, record_to_row
    from keto.data.store import new_meta, write_part

    points, kps, yaws = trials
    folder = tmp_path / "ds"
    (folder / "shards" / "shard-000").mkdir(parents=True)
    (folder / "dataset.json").write_text(json.dumps(new_meta("push")))
    rows = []
    for i in range(4):
        action = np.array([*kps[i, 0], yaws[i], 0.5, 0.0, 0.0])
        rows.append(record_to_row({"seed": i, "episode": i, "points": points[i], "keypoints": kps[i], "action": action,
                                   "grasp_yaw": yaws[i], "target": np.zeros(3), "receiver": np.zeros(3),
                                   "success": i != 1, "grasped": True, "tool": f"train/hammer/{i:04d}",
                                   "failure": None, "policy": "heuristic", "policy_version": "1"}, "push"))
    write_part(folder / "shards" / "shard-000" / "part-000001.h5", rows, {"task": "push"}, Schema.for_task("push"))
    lib = TemplateLibrary.from_datasets([folder])
    assert lib.tools.tolist() == ["train/hammer/0000", "train/hammer/0002", "train/hammer/0003"]
    assert np.allclose(lib.grasp_yaw, yaws[[0, 2, 3]])
    assert lib.meta["task"] == "push" and lib.meta["sources"] == [str(folder)]
    assert TemplateLibrary.open(tmp_path).digest == lib.digest  # a folder of dataset folders
    with pytest.raises(KetoError, match="holds push trials, not hammer"):
        TemplatePolicy("hammer", lib)


def one_line(excinfo) -> str:
    message = str(excinfo.value)
    assert message and "\n" not in message
    return message


def test_errors_are_one_line(trials, tmp_path, policy, library):
    points, kps, _ = trials
    n = len(points)
    with pytest.raises(KetoError) as e:
        TemplateLibrary.from_arrays(points, kps, np.zeros(n, bool))
    assert "no successful trials" in one_line(e)
    with pytest.raises(KetoError) as e:
        TemplateLibrary.from_arrays(points[:, :, :2], kps, np.ones(n, bool))
    assert "shape" in one_line(e)
    with pytest.raises(KetoError) as e:
        TemplateLibrary.from_arrays(points, kps[:-1], np.ones(n, bool))
    assert "shape" in one_line(e)
    bad = points.copy()
    bad[2, 5] = np.nan
    with pytest.raises(KetoError) as e:
        TemplateLibrary.from_arrays(bad, kps, np.ones(n, bool))
    assert "NaN" in one_line(e)
    TemplateLibrary.from_arrays(bad, kps, np.arange(n) != 2)  # a failed trial's bad cloud is never used
    query = points[0].copy()
    query[7] = np.nan
    with pytest.raises(ValueError) as e:
        policy.keypoints({"points": query}, np.random.default_rng(0))
    assert "NaN" in one_line(e)
    with pytest.raises(ValueError) as e:
        policy.keypoints({"points": points[0, :, :2]}, np.random.default_rng(0))
    one_line(e)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip file")
    with pytest.raises(KetoError) as e:
        TemplateLibrary.load(junk)
    one_line(e)
    # a library of another kind or another format version is refused by name
    good = dict(np.load(library.save(tmp_path / "good.npz")))
    for change, message in (({"format": "keto-dataset"}, "not a keto template library"),
                            ({"format_version": 99}, "format version 99")):
        meta = {**json.loads(str(good["meta"])), **change}
        np.savez(tmp_path / "other.npz", **{**good, "meta": np.array(json.dumps(meta))})
        with pytest.raises(KetoError, match=message) as e:
            TemplateLibrary.load(tmp_path / "other.npz")
        one_line(e)
    with pytest.raises(KetoError) as e:
        TemplatePolicy("hammer", tmp_path / "missing.npz")
    one_line(e)
    with pytest.raises(KetoError) as e:
        TemplatePolicy("juggle", tmp_path / "missing.npz")
    one_line(e)


# ------------------------------------------------------------------------------------ episode

def test_push_episode_with_a_template_from_another_pose():
    """A template recorded from one push episode drives an episode with the same tool at another pose."""
    from keto.env import KetoEnv
    from keto.policies.heuristic import HeuristicPolicy

    env = KetoEnv("push", "test/hammer")
    try:
        obs, _ = env.reset(seed=0, options={"tool_index": 0})
        kp = HeuristicPolicy("push").keypoints(obs, np.random.default_rng(0))
        lib = TemplateLibrary.from_arrays(obs["points"][None], kp.as_array()[None], np.ones(1, bool),
                                          grasp_yaw=np.array([kp.grasp_yaw]), meta={"task": "push"})
        policy = TemplatePolicy("push", lib)
        obs, _ = env.reset(seed=1, options={"tool_index": 0})
        action = policy.act(obs, np.random.default_rng(1))
        assert action.shape == (7,) and np.all(np.isfinite(action))
        moved = policy.last_match.apply(lib.keypoints[0])
        gap = np.min(np.linalg.norm(obs["points"][:, :2] - moved[1, :2], axis=1))
        assert gap < 0.02, f"the transferred function point is {gap:.3f} m from the new cloud"
        _, reward, terminated, _, outcome = env.step(action)
        assert isinstance(outcome, dict) and "success" in outcome and terminated
    finally:
        env.close()
