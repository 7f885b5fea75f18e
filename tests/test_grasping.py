"""Cloud-only grasp candidates: real env clouds checked against the true tool geometry, synthetic
clouds with known answers, determinism, selection and input checks."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from keto import grasping
from keto.env import KetoEnv
from keto.grasping import GraspCandidates, NoGraspError, mass_centre, sample_grasps, select_grasp

SEEDS = range(10)
#: inner faces of the open fingers, from the finger meshes (their AABBs say 3.6 cm)
OPEN_HALF_GAP = 0.039
FINGER_REACH = 0.0705  # outer faces of the open fingers
FINGERTIP = 0.011
HAND_UNDERSIDE = 0.035


def _scenes(tools: str) -> list[tuple[np.ndarray, np.ndarray, str]]:
    """(cloud, dense true surface in the world, tool name) for the first seeds of a set."""
    env = KetoEnv("push", tools)
    try:
        out = []
        for seed in SEEDS:
            obs, info = env.reset(seed=seed)
            state = env.privileged()
            rotation = Rotation.from_quat(state["tool_quaternion"])
            surface = rotation.apply(state["tool"].sample_surface(20_000, np.random.default_rng(0)))
            out.append((obs["points"], surface + state["tool_position"], info["tool"]))
        return out
    finally:
        env.close()


@pytest.fixture(scope="module")
def scenes() -> dict[str, list]:
    return {tools: _scenes(tools) for tools in ("test/hammer", "test/other")}


def box_cloud(length: float, width: float, height: float, rng: np.random.Generator, count: int = 1024,
              centre=(0.45, -0.2), yaw: float = 0.0) -> np.ndarray:
    """The top face of a box lying on the table, as the camera would see it."""
    local = rng.uniform(-0.5, 0.5, (count, 2)) * [length, width]
    c, s = np.cos(yaw), np.sin(yaw)
    xy = local @ np.array([[c, s], [-s, c]]) + centre
    return np.column_stack([xy, np.full(count, height)])


def grasp_frame(points: np.ndarray, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(u along the heading, v along the closing axis) of world points."""
    d = points[:, :2] - pose[:2]
    yaw = pose[3]
    return d @ [np.cos(yaw), np.sin(yaw)], d @ [-np.sin(yaw), np.cos(yaw)]


# ------------------------------------------------------------------------------- env clouds
@pytest.mark.parametrize("tools", ["test/hammer", "test/other"])
def test_every_tool_gets_candidates(scenes, tools):
    for seed, (points, _, name) in zip(SEEDS, scenes[tools], strict=True):
        candidates = sample_grasps(points, np.random.default_rng(seed))
        assert len(candidates) > 0, f"no grasp for {name}"
        assert candidates.poses.shape == (len(candidates), 4)
        assert np.all((candidates.quality >= 0) & (candidates.quality <= 1))
        assert np.all(candidates.widths <= grasping.MAX_WIDTH)
        assert np.all(candidates.alignment >= np.cos(grasping.FRICTION_CONE) - 1e-9)


@pytest.mark.parametrize("tools", ["test/hammer", "test/other"])
def test_candidates_fit_the_open_gripper_on_the_true_geometry(scenes, tools):
    """Checked against the tool's real surface, which the sampler never saw."""
    for seed, (points, surface, name) in zip(SEEDS, scenes[tools], strict=True):
        candidates = sample_grasps(points, np.random.default_rng(seed))
        for pose in candidates.poses:
            u, v = grasp_frame(surface, pose)
            above_tips = surface[:, 2] > pose[2] - FINGERTIP
            under_fingers = (np.abs(u) <= grasping.FINGER_HALF_LENGTH) & above_tips & (np.abs(v) < FINGER_REACH)
            # everything the descending fingers could land on lies between them
            if under_fingers.any():
                assert np.abs(v[under_fingers]).max() < OPEN_HALF_GAP, f"{name}: too wide at {pose}"
            # and the fingers close on something
            assert (under_fingers & (np.abs(v) < OPEN_HALF_GAP)).sum() > 0, f"{name}: nothing to grasp at {pose}"
            under_hand = ((np.abs(u) <= grasping.HAND_HALF_ALONG) & (np.abs(v) <= grasping.HAND_HALF_ACROSS)
                          & (surface[:, 2] > pose[2] + HAND_UNDERSIDE))
            assert not under_hand.any(), f"{name}: the hand body hits the tool at {pose}"


@pytest.mark.parametrize("tools", ["test/hammer", "test/other"])
def test_fingertips_clear_the_table(scenes, tools):
    for seed, (points, _, _) in zip(SEEDS, scenes[tools], strict=True):
        candidates = sample_grasps(points, np.random.default_rng(seed))
        assert np.all(candidates.poses[:, 2] - FINGERTIP >= 0.003)


def test_table_height_is_respected(scenes):
    points = scenes["test/hammer"][0][0].astype(np.float64)
    low = sample_grasps(points, np.random.default_rng(3))
    raised = sample_grasps(points + [0.0, 0.0, 0.1], np.random.default_rng(3), table_z=0.1)
    assert len(low) == len(raised) > 0
    np.testing.assert_allclose(raised.poses[:, 2], low.poses[:, 2] + 0.1, atol=1e-9)
    np.testing.assert_allclose(raised.poses[:, [0, 1, 3]], low.poses[:, [0, 1, 3]], atol=1e-9)


def test_deterministic_for_one_generator_state(scenes):
    points = scenes["test/other"][1][0]
    a = sample_grasps(points, np.random.default_rng(7))
    b = sample_grasps(points, np.random.default_rng(7))
    c = sample_grasps(points, np.random.default_rng(8))
    for field in ("poses", "quality", "widths", "alignment", "levers", "contacts"):
        assert np.array_equal(getattr(a, field), getattr(b, field)), field
    assert not np.array_equal(a.poses, c.poses)


def test_best_candidate_lifts_near_the_true_centre_of_mass(scenes):
    """The quality favours grasps near the mass centre: the best one is on the handle's middle third."""
    env = KetoEnv("push", "test/hammer")
    try:
        for seed in range(3):
            obs, _ = env.reset(seed=seed)
            state = env.privileged()
            com = Rotation.from_quat(state["tool_quaternion"]).apply(state["tool"].mass_properties.com)
            com = com + state["tool_position"]
            candidates = sample_grasps(obs["points"], np.random.default_rng(seed))
            best = candidates.poses[candidates.best()]
            assert np.linalg.norm(best[:2] - com[:2]) < 0.08
            assert np.linalg.norm(mass_centre(obs["points"][:, :2]) - com[:2]) < 0.04
    finally:
        env.close()


# ------------------------------------------------------------------------------- synthetic clouds
def test_narrow_box_is_grasped_across_its_width():
    rng = np.random.default_rng(0)
    yaw = 0.6
    points = box_cloud(0.25, 0.03, 0.03, rng, yaw=yaw)
    candidates = sample_grasps(points, rng)
    assert len(candidates) > 0
    heading_error = np.abs((candidates.yaws - yaw + np.pi / 2) % np.pi - np.pi / 2)
    assert np.all(heading_error < np.deg2rad(35))  # a 30 degree cone, normals from a raster
    # straight across is the most antipodal (raster normals are good to a few degrees)
    assert heading_error[np.argmax(candidates.alignment)] < np.deg2rad(8)
    assert np.all(candidates.widths >= 0.028) and np.median(candidates.widths) < 0.035
    np.testing.assert_allclose(candidates.poses[:, 2], 0.03 - grasping.GRASP_DEPTH, atol=1e-9)
    # centred across the box (closing straight across; a slanted line near an end is not)
    _, v = grasp_frame(candidates.positions, np.array([0.45, -0.2, 0.0, yaw]))
    straight = heading_error < np.deg2rad(10)
    assert straight.sum() > 10 and np.all(np.abs(v[straight]) < 0.003)


def test_too_wide_box_gives_no_grasp_across_its_width():
    rng = np.random.default_rng(1)
    yaw = -0.4
    points = box_cloud(0.25, 0.10, 0.03, rng, yaw=yaw)
    candidates = sample_grasps(points, rng, count=64)
    # a closing axis within 45 degrees of the box's width would have to span >= 10 cm
    closing_error = np.abs((candidates.yaws - yaw + np.pi / 2) % np.pi - np.pi / 2)
    assert not np.any(closing_error < np.pi / 4)
    assert len(candidates) == 0  # and the 25 cm length does not fit either


def test_a_thin_box_on_the_table_is_grasped_above_the_table():
    rng = np.random.default_rng(2)
    candidates = sample_grasps(box_cloud(0.25, 0.03, 0.012, rng), rng)
    assert len(candidates) > 0
    assert np.all(candidates.poses[:, 2] - FINGERTIP >= 0.003)


def test_hand_body_must_clear_a_tall_neighbour():
    """A 10 cm post 9 cm beside a handle: the open fingers pass it, the hand body does not."""
    rng = np.random.default_rng(3)
    handle = box_cloud(0.25, 0.03, 0.025, rng, count=900, centre=(0.45, -0.2))
    post = box_cloud(0.02, 0.02, 0.10, rng, count=124, centre=(0.45, -0.2 + 0.09))
    candidates = sample_grasps(np.concatenate([handle, post]), rng, max_lever=None)
    assert len(candidates) > 0
    for pose in candidates.poses:
        u, v = grasp_frame(post, pose)
        under = (np.abs(u) <= grasping.HAND_HALF_ALONG) & (np.abs(v) <= grasping.HAND_HALF_ACROSS)
        assert not np.any(under & (post[:, 2] > pose[2] + HAND_UNDERSIDE)), pose
    # straight across the handle, nowhere beside the post
    on_handle = (np.abs(candidates.positions[:, 1] + 0.2) < 0.01) & (np.abs(np.sin(candidates.yaws)) < 0.15)
    beside = np.abs(candidates.positions[:, 0] - 0.45) < grasping.HAND_HALF_ALONG + 0.01
    assert on_handle.any() and not (on_handle & beside).any()
    # without the post, grasps there exist
    alone = sample_grasps(handle, np.random.default_rng(3), max_lever=None)
    assert (np.abs(alone.positions[:, 0] - 0.45) < grasping.HAND_HALF_ALONG).any()


def test_degenerate_cloud_gives_no_candidates():
    assert len(sample_grasps(np.zeros((1024, 3)), np.random.default_rng(0))) == 0


# ------------------------------------------------------------------------------- selection
def synthetic(poses, quality) -> GraspCandidates:
    poses = np.asarray(poses, dtype=float)
    k = len(poses)
    return GraspCandidates(poses, np.asarray(quality, dtype=float), np.full(k, 0.03), np.ones(k), np.zeros(k),
                           np.zeros((k, 2, 2)))


def test_select_picks_the_nearest_in_xy():
    c = synthetic([[0.40, -0.20, 0.02, 0.0], [0.50, -0.20, 0.05, 1.0], [0.45, -0.30, 0.02, 0.5]], [0.9, 0.1, 0.9])
    pose, index = select_grasp(c, np.array([0.51, -0.19, 0.30]))  # the height plays no part
    assert index == 1
    np.testing.assert_array_equal(pose, c.poses[1])
    pose[0] = 9.0
    assert c.poses[1, 0] == 0.50  # a copy


def test_select_breaks_ties_within_5mm_by_quality():
    c = synthetic([[0.400, 0.0, 0.02, 0.0], [0.404, 0.0, 0.02, 0.3], [0.409, 0.0, 0.02, 0.6]], [0.2, 0.8, 0.95])
    # distances 0, 4, 9 mm: the first two tie, the third is too far to count
    assert select_grasp(c, [0.400, 0.0, 0.0])[1] == 1
    # a 2-vector keypoint works too
    assert select_grasp(c, [0.4045, 0.0])[1] == 2


def test_select_on_real_candidates_matches_brute_force(scenes):
    points = scenes["test/hammer"][2][0]
    c = sample_grasps(points, np.random.default_rng(0))
    rng = np.random.default_rng(1)
    for key in points[rng.integers(len(points), size=20)]:
        _, index = select_grasp(c, key)
        d = np.linalg.norm(c.poses[:, :2] - key[:2], axis=1)
        assert d[index] <= d.min() + grasping.TIE_DISTANCE
        tied = d <= d.min() + grasping.TIE_DISTANCE
        assert c.quality[index] == c.quality[tied].max()


def test_select_without_candidates_raises_no_grasp_error():
    with pytest.raises(NoGraspError, match="no grasp candidates") as err:
        select_grasp(GraspCandidates.empty(), np.zeros(3))
    assert isinstance(err.value, ValueError)
    with pytest.raises(NoGraspError):
        GraspCandidates.empty().best()


@pytest.mark.parametrize("key", [[np.nan, 0.0, 0.0], [1.0], [[0.1, 0.2, 0.3]] * 2, "abc"])
def test_select_rejects_a_bad_keypoint(key):
    c = synthetic([[0.4, 0.0, 0.02, 0.0]], [0.5])
    with pytest.raises(ValueError):
        select_grasp(c, key)


# ------------------------------------------------------------------------------- input checks
@pytest.mark.parametrize("points, message", [
    (np.full((100, 3), np.nan), "NaN"),
    (np.zeros((0, 3)), "empty"),
    (np.zeros((100, 2)), "shape"),
    (np.zeros(300), "shape"),
    (np.zeros((4, 100, 3)), "shape"),
    ([["a", "b", "c"]], "array of numbers"),
])
def test_bad_points_raise_one_line_value_error(points, message):
    with pytest.raises(ValueError, match=message) as err:
        sample_grasps(points, np.random.default_rng(0))
    assert "\n" not in str(err.value)


def test_one_nan_point_is_enough_to_refuse():
    points = box_cloud(0.25, 0.03, 0.03, np.random.default_rng(0))
    points[17, 2] = np.inf
    with pytest.raises(ValueError, match="1 row"):
        sample_grasps(points, np.random.default_rng(0))


@pytest.mark.parametrize("kwargs", [{"count": 0}, {"count": 2.5}, {"count": True}, {"table_z": np.nan},
                                    {"max_lever": 0.0}])
def test_bad_arguments_raise_value_error(kwargs):
    points = box_cloud(0.25, 0.03, 0.03, np.random.default_rng(0))
    with pytest.raises(ValueError):
        sample_grasps(points, np.random.default_rng(0), **kwargs)


def test_rng_must_be_a_generator():
    with pytest.raises(TypeError, match="Generator"):
        sample_grasps(box_cloud(0.25, 0.03, 0.03, np.random.default_rng(0)), 0)


def test_helpers():
    rng = np.random.default_rng(4)
    c = sample_grasps(box_cloud(0.25, 0.03, 0.03, rng), rng, count=8)
    assert len(c) == 8
    assert c.positions.shape == (8, 3) and c.yaws.shape == (8,)
    np.testing.assert_allclose(np.linalg.norm(c.closing_axes, axis=1), 1.0)
    sub = c.take([3, 1])
    np.testing.assert_array_equal(sub.poses, c.poses[[3, 1]])
    assert len(c.take(c.quality > 2)) == 0
    action = c.action(2, [0.6, 0.1], 0.5)
    np.testing.assert_array_equal(action, [*c.poses[2], 0.6, 0.1, 0.5])
    assert c.quality[c.best()] == c.quality.max()
