"""The gymnasium environment: API conformance, observations, determinism, outcomes and task physics."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

import keto
from keto.env import FAILURES, KetoEnv, measurements
from keto.errors import KetoError
from keto.evaluation import EvalConfig, policy_rng, run_episode
from keto.keypoints import Keypoints
from keto.methods import make_policy
from keto.policies.base import keypoints_to_action
from keto.sim.camera import NUM_POINTS, CameraConfig
from keto.sim.pybullet import p
from keto.tasks import TASKS
from keto.tasks.contacts import PHASES
from keto.tasks.hammer import Hammer
from keto.tools import builtin_set, export_tool, load_mesh, load_urdf

#: every cloud point must lie this close to the tool's true surface (m)
SURFACE_TOLERANCE = 0.005


@pytest.fixture(scope="module")
def hammer_env():
    env = KetoEnv("hammer", "test/hammer")
    yield env
    env.close()


def oracle_action(env: KetoEnv, task: str, seed: int, tool_index: int = 0):
    obs, _ = env.reset(seed=seed, options={"tool_index": tool_index})
    return obs, make_policy("oracle", task).act(obs, policy_rng(seed), env.privileged())


def world_surface(env: KetoEnv, count: int = 40_000) -> np.ndarray:
    """Dense samples of the settled tool's surface, world frame."""
    state = env.privileged()
    rotation = Rotation.from_quat(state["tool_quaternion"])
    local = state["tool"].sample_surface(count, np.random.default_rng(0))
    return rotation.apply(local) + state["tool_position"]


# ------------------------------------------------------------------------------------ gym API

@pytest.mark.parametrize("env_id", keto.ENV_IDS)
def test_gymnasium_env_checker(env_id):
    env = gym.make(env_id)
    try:
        with warnings.catch_warnings():
            # the checker only recommends a normalised action space; the action is in metres/radians
            warnings.filterwarnings("ignore", message=".*symmetric and normalized space.*")
            check_env(env.unwrapped)
    finally:
        env.close()


def test_env_ids_cover_every_task():
    assert set(keto.ENV_IDS) == {"keto/Hammer-v0", "keto/Push-v0", "keto/Reach-v0", "keto/Pull-v0"}
    for env_id in keto.ENV_IDS:
        assert env_id in gym.registry


def test_step_before_reset_and_second_step_are_refused():
    env = KetoEnv("push", "test/hammer:1")
    try:
        with pytest.raises(RuntimeError):
            env.step(np.zeros(7))
        env.reset(seed=0)
        _, _, terminated, truncated, _ = env.step(np.array([0.3, 0.2, 0.05, 0.0, 0.3, 0.2, 0.0]))
        assert terminated and not truncated
        with pytest.raises(RuntimeError):  # one action per episode
            env.step(np.zeros(7))
    finally:
        env.close()


# -------------------------------------------------------------------------------- observation

@pytest.mark.parametrize("tools, seed", [("test/hammer", 0), ("test/hammer", 1), ("test/other", 2)])
def test_observation_is_a_cloud_of_the_tool_in_view(tools, seed):
    env = KetoEnv("hammer", tools)
    try:
        obs, info = env.reset(seed=seed)
        assert env.observation_space.contains(obs)
        points = obs["points"]
        assert points.shape == (NUM_POINTS, 3) and points.dtype == np.float32
        assert np.isfinite(points).all()
        for key in ("target", "receiver"):
            assert obs[key].shape == (3,) and obs[key].dtype == np.float32 and np.isfinite(obs[key]).all()
        assert info["pixels"] >= NUM_POINTS // 2

        # on or above the table top, and inside the top-down camera's view pyramid
        assert points[:, 2].min() > -0.005
        assert points[:, 2].max() < 0.1
        camera = CameraConfig()
        half = np.tan(np.deg2rad(camera.fov) / 2) * (camera.height - points[:, 2].astype(float))
        assert np.all(np.abs(points[:, 0] - camera.target[0]) <= half + 1e-3)
        assert np.all(np.abs(points[:, 1] - camera.target[1]) <= half + 1e-3)

        # every point is on the tool (not the table, the robot or a task object)
        distance, _ = cKDTree(world_surface(env)).query(points.astype(float))
        assert distance.max() < SURFACE_TOLERANCE, f"{info['tool']}: a point is {distance.max() * 1000:.1f} mm off"
        # and the cloud spreads over the tool rather than a corner of it
        extent = np.ptp(points[:, :2], axis=0).max()
        tool_length = np.ptp(env.privileged()["tool"].bounds()[:, :2], axis=0).max()
        assert extent > 0.7 * tool_length
    finally:
        env.close()


def test_same_seed_same_observation_and_outcome(hammer_env):
    env = hammer_env
    runs = []
    for _ in range(2):
        obs, info = env.reset(seed=7)
        pose = env.privileged()
        action = make_policy("oracle", "hammer").act(obs, policy_rng(7), pose)
        _, reward, _, _, outcome = env.step(action)
        runs.append((obs, info, pose["tool_position"], pose["tool_quaternion"], action, reward, env.evaluate(),
                     outcome))
    (obs_a, info_a, pos_a, quat_a, act_a, rew_a, eval_a, out_a), (obs_b, info_b, pos_b, quat_b, act_b, rew_b,
                                                                  eval_b, out_b) = runs
    for key in obs_a:
        assert obs_a[key].tobytes() == obs_b[key].tobytes(), key
    assert info_a == info_b
    assert pos_a.tobytes() == pos_b.tobytes() and quat_a.tobytes() == quat_b.tobytes()
    assert act_a.tobytes() == act_b.tobytes()
    assert rew_a == rew_b
    assert eval_a == eval_b and out_a == out_b
    assert eval_a == out_a  # evaluate() is the outcome step() reported


_REPLAY = """
import json
from keto.evaluation import EvalConfig, run_episode
record = run_episode(EvalConfig(task="push", policy="oracle", episodes=1), 0)
record.pop("seconds")
record.pop("timings")
print(json.dumps(record, sort_keys=True))
"""


def _replay_line(record: dict) -> str:
    record = {k: v for k, v in record.items() if k not in ("seconds", "timings")}
    return json.dumps(record, sort_keys=True)


def test_same_episode_bit_identical_in_separate_processes():
    runs = [subprocess.Popen([sys.executable, "-c", _REPLAY], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True) for _ in range(2)]
    outputs = []
    for proc in runs:
        out, err = proc.communicate(timeout=120)
        assert proc.returncode == 0, err
        outputs.append(out)
    assert outputs[0] == outputs[1]
    in_process = _replay_line(run_episode(EvalConfig(task="push", policy="oracle", episodes=1), 0))
    assert outputs[0].strip() == in_process
    record = json.loads(in_process)
    assert record["seed"] == 0 and record["tool"] == "test/hammer/0000"


def test_different_seeds_drop_the_tool_differently(hammer_env):
    env = hammer_env
    clouds, positions, rotations = [], [], []
    for seed in (0, 1, 2):
        obs, _ = env.reset(seed=seed, options={"tool_index": 0})
        state = env.privileged()
        clouds.append(obs["points"])
        positions.append(state["tool_position"])
        rotations.append(Rotation.from_quat(state["tool_quaternion"]))
    for i in range(3):
        for j in range(i + 1, 3):
            shift = np.linalg.norm(positions[i][:2] - positions[j][:2])
            turn = (rotations[i].inv() * rotations[j]).magnitude()
            assert shift > 1e-3 or turn > 1e-2, (i, j)
            assert not np.array_equal(clouds[i], clouds[j])
            # the same tool lying elsewhere: the clouds' footprints differ
            a, b = cKDTree(clouds[i][:, :2]), cKDTree(clouds[j][:, :2])
            assert max(a.query(clouds[j][:, :2])[0].max(), b.query(clouds[i][:, :2])[0].max()) > 0.005


def test_random_tool_choice_follows_the_seed():
    env = KetoEnv("hammer", "test/hammer")
    try:
        picks = [env.reset(seed=s)[1]["tool_index"] for s in (0, 1, 2, 3, 0)]
    finally:
        env.close()
    assert picks[0] == picks[4]
    assert len(set(picks[:4])) > 1


# ---------------------------------------------------------------------------------- outcomes

@pytest.mark.parametrize("task", ["hammer", "push", "reach", "pull"])
def test_noop_never_succeeds(task):
    record = run_episode(EvalConfig(task=task, policy="noop", episodes=1), 0)
    assert record["success"] is False
    assert record["failure"] in FAILURES
    assert record["grasped"] is False


@pytest.mark.parametrize("task", ["hammer", "push", "reach", "pull"])
def test_oracle_succeeds_on_an_easy_episode(task):
    record = run_episode(EvalConfig(task=task, policy="oracle", tools="test/hammer", episodes=1), 0)
    assert record["success"] is True, record
    assert record["failure"] is None and record["grasped"] is True


def _step(env: KetoEnv, action, seed: int = 0) -> dict:
    env.reset(seed=seed, options={"tool_index": 0})
    obs, reward, terminated, truncated, outcome = env.step(action)
    assert terminated and not truncated
    assert reward == 0.0 and outcome["success"] is False
    assert outcome == env.evaluate()
    return outcome


def test_unreachable_actions_are_recorded_not_raised(hammer_env):
    _, oracle = oracle_action(hammer_env, "hammer", 0)
    far_grasp = np.array([1.5, 0.0, 0.02, 0.0, 0.6, 0.1, 0.0])
    far_final = np.concatenate([oracle[:4], [1.5, 0.8, oracle[6]]])
    for action in (far_grasp, far_final):
        outcome = _step(hammer_env, action)
        assert outcome["failure"] == "ik_unreachable", outcome
        assert outcome["grasped"] is False
        assert "detail" in outcome and "\n" not in outcome["detail"]


@pytest.mark.parametrize("action", [
    np.full(7, np.nan),
    np.array([0.45, -0.22, 0.02, 0.0, np.nan, 0.1, 0.0]),
    np.array([0.45, -0.22, 0.02, 0.0, 0.6, np.inf, 0.0]),
    np.zeros(3),
], ids=["all-nan", "one-nan", "inf", "wrong-shape"])
def test_invalid_actions(hammer_env, action):
    outcome = _step(hammer_env, action)
    assert outcome["failure"] == "invalid_action"


def test_grasp_in_empty_air_fails_the_grasp(hammer_env):
    # above the table, well away from the tool's spawn region and the peg
    outcome = _step(hammer_env, np.array([0.30, 0.25, 0.05, 0.0, 0.30, 0.25, 0.0]))
    assert outcome["failure"] == "grasp_failed"
    assert outcome["grasped"] is False


def test_hammer_peg_needs_a_strike_not_a_steady_push(hammer_env, monkeypatch):
    env = hammer_env
    start, end, speed = Hammer(layout="fixed").stroke()
    assert speed > 0.3  # the real stroke is a strike

    _, action = oracle_action(env, "hammer", 0)
    struck = env.step(action)[4]
    assert struck["grasped"] and struck["held"]
    assert struck["peg_driven"] >= 0.01
    assert struck["success"] is True

    # the same tool, drop and action, only the stroke is a slow steady push over the same path
    monkeypatch.setattr(Hammer, "stroke", lambda self: (start, end, 0.02))
    _, slow_action = oracle_action(env, "hammer", 0)
    np.testing.assert_array_equal(slow_action, action)
    pushed = env.step(slow_action)[4]
    assert pushed["grasped"] and pushed["held"]
    assert pushed["peg_driven"] < 0.01
    assert pushed["success"] is False and pushed["failure"] == "task_failed"


def _hand_first(env: KetoEnv, task: str, seed: int) -> dict:
    """The oracle's episode with function point = grasp point: the hand itself goes to the target."""
    obs, _ = env.reset(seed=seed, options={"tool_index": 0})
    kp = make_policy("oracle", task).keypoints(obs, policy_rng(seed), env.privileged())
    hand_first = Keypoints(kp.grasp, kp.grasp_yaw, kp.grasp.copy(), kp.grasp + (kp.effect - kp.function))
    return env.step(keypoints_to_action(hand_first, obs["target"].astype(float), obs["receiver"].astype(float)))[4]


def _robot_links(env: KetoEnv) -> set[str]:
    robot, client = env.sim.body("robot"), env.sim.client
    return {p.getJointInfo(robot, j, physicsClientId=client)[12].decode()
            for j in range(p.getNumJoints(robot, physicsClientId=client))}


@pytest.mark.parametrize("task, seed", [("reach", 0), ("hammer", 1), ("push", 2)])
def test_the_hand_on_the_target_fails_as_robot_contact(task, seed):
    env = KetoEnv(task, "test/hammer")
    try:
        outcome = _hand_first(env, task, seed)
        links = _robot_links(env)
    finally:
        env.close()
    assert outcome["success"] is False
    assert outcome["failure"] == "robot_contact", outcome
    assert outcome["contact_link"] in links and outcome["contact_link"].startswith("panda_")
    names = set(TASKS[task].fixtures) | set(TASKS[task].objects)
    assert outcome["contact_body"] in names
    assert outcome["contact_phase"] in PHASES[2:]  # the hand reached the scene with the tool held
    if task != "reach":  # the hand moved the objects it touched: the goal alone would have counted
        assert outcome["goal"] is True and outcome["held"] is True
        assert max(outcome["robot_contact_steps"]) > 0


def test_push_hand_moving_a_cylinder_the_tool_never_touched_is_recorded():
    env = KetoEnv("push", "test/hammer")
    try:
        outcome = _hand_first(env, "push", 2)
    finally:
        env.close()
    hand_only = [i for i in range(3) if outcome["tool_contact_steps"][i] == 0]
    assert hand_only, outcome
    for i in hand_only:
        assert outcome["robot_contact_steps"][i] > 0 and outcome["moved"][i] >= 0.05


def test_oracle_push_moves_every_cylinder_with_the_tool_alone():
    env = KetoEnv("push", "test/hammer")
    try:
        _, action = oracle_action(env, "push", 0)
        outcome = env.step(action)[4]
    finally:
        env.close()
    assert outcome["success"] is True and outcome["failure"] is None
    assert outcome["robot_contact_steps"] == [0, 0, 0]
    assert min(outcome["tool_contact_steps"]) > 0
    assert outcome["contact_link"] == outcome["contact_body"] == outcome["contact_phase"] == ""
    # planar displacement over the whole action covers the push along the force direction
    assert all(m >= a - 1e-9 for m, a in zip(outcome["object_moved"], outcome["moved"], strict=True))
    assert max(outcome["tilt"]) < 30 and outcome["toppled"] == [False, False, False]
    assert 0.0 <= outcome["slip"] < 0.02 and 0.0 <= outcome["slip_angle"] < 15.0


@pytest.mark.parametrize("where", ["on_its_side", "off_the_table"])
def test_push_a_toppled_cylinder_fails(where):
    env = KetoEnv("push", "test/hammer")
    try:
        obs, action = oracle_action(env, "push", 0)
        body = env.sim.body("cylinder2")
        position, _ = env.sim.pose(body)
        if where == "on_its_side":  # lying across the push direction, beside the row
            pose = ([position[0], position[1] + 0.03, 0.02], p.getQuaternionFromEuler([np.pi / 2, 0.0, 0.0]))
        else:  # past the table's edge: it falls
            pose = ([position[0], 0.85, position[2]], [0.0, 0.0, 0.0, 1.0])
        p.resetBasePositionAndOrientation(body, pose[0], pose[1], physicsClientId=env.sim.client)
        outcome = env.step(action)[4]
    finally:
        env.close()
    assert outcome["failure"] == "object_toppled", outcome
    assert outcome["success"] is False and outcome["toppled"][2] is True
    assert outcome["toppled"][:2] == [False, False]
    if where == "on_its_side":
        assert outcome["tilt"][2] > 60


def test_grasp_failure_ranks_before_robot_contact(hammer_env):
    env = hammer_env
    obs, _ = env.reset(seed=0, options={"tool_index": 0})
    # close the empty hand on the peg's free end: the hand touches a fixture while grasping
    target = obs["target"].astype(float)
    outcome = env.step(np.array([target[0] - 0.01, target[1], target[2], 0.0, 0.3, 0.25, 0.0]))[4]
    assert outcome["failure"] == "grasp_failed", outcome
    assert outcome["contact_phase"] in ("grasp", "lift") and outcome["contact_body"] in ("peg", "slot")


def _assert_declared(task: str, outcome: dict) -> None:
    """Exactly the declared measurements, each None (not measured) or of its shape and dtype."""
    declared = measurements(task)
    assert set(outcome) - {"success", "grasped", "failure"} == {m.name for m in declared}
    kinds = {"float64": float, "int64": int, "bool": bool, "str": str}
    for m in declared:
        value = outcome[m.name]
        if value is None:
            continue
        assert np.shape(value) == m.shape, m
        for item in np.asarray(value, dtype=object).ravel() if m.shape else [value]:
            assert type(item) is kinds[m.dtype], (m, value)


@pytest.mark.parametrize("task", ["hammer", "push", "reach", "pull"])
def test_every_outcome_holds_exactly_the_declared_measurements(task):
    declared = measurements(task)
    assert len({m.name for m in declared}) == len(declared)
    assert declared[-len(TASKS[task].all_measurements()):] == TASKS[task].all_measurements()  # no world needed
    env = KetoEnv(task, "test/hammer")
    try:
        _, action = oracle_action(env, task, 0)
        acted = env.step(action)[4]
        _assert_declared(task, acted)
        assert acted["success"] is True
        assert all(acted[m.name] is not None for m in measurements(task)), acted  # an acting episode measures all
        n = len(TASKS[task].objects)
        assert len(acted["tool_contact_steps"]) == n and n >= 1
        env.reset(seed=0)
        invalid = env.step(np.full(7, np.nan))[4]  # nothing moved, so nothing was measured
        _assert_declared(task, invalid)
        assert invalid["detail"] == ""
        assert all(value is None for key, value in invalid.items() if key not in ("success", "grasped", "failure",
                                                                                 "detail")), invalid
    finally:
        env.close()


# ------------------------------------------------------------------------------- user tools

@pytest.fixture(scope="module")
def user_tools(tmp_path_factory):
    """A user's OBJ (one part of an exported built-in tool) and a user's URDF (no manifest)."""
    folder = export_tool(builtin_set("test/hammer", 1)[0], tmp_path_factory.mktemp("export"))
    mesh_tool = load_mesh(folder / "part_00.obj")
    urdf_folder = tmp_path_factory.mktemp("urdf")
    for item in folder.iterdir():
        if item.name != "manifest.json":
            shutil.copy(item, urdf_folder / item.name)
    urdf_tool = load_urdf(urdf_folder / "tool.urdf")
    return {"mesh": mesh_tool, "urdf": urdf_tool}


@pytest.mark.parametrize("kind", ["mesh", "urdf"])
def test_oracle_refuses_a_user_tool(user_tools, kind):
    tool = user_tools[kind]
    assert not tool.labelled and tool.kind == kind
    env = KetoEnv("hammer", [tool])
    try:
        obs, info = env.reset(seed=0)
        assert info["tool"] == tool.name
        assert obs["points"].shape == (NUM_POINTS, 3)
        with pytest.raises(KetoError) as excinfo:
            make_policy("oracle", "hammer").act(obs, policy_rng(0), env.privileged())
    finally:
        env.close()
    message = str(excinfo.value)
    assert message and "\n" not in message
    assert tool.name in message and "label" in message


def test_run_refuses_oracle_on_a_folder_of_user_meshes(tmp_path):
    import trimesh

    from keto.evaluation import run

    trimesh.creation.box(extents=(0.22, 0.03, 0.02)).export(tmp_path / "stick.obj")
    with pytest.raises(KetoError) as excinfo:
        run(EvalConfig(task="hammer", policy="oracle", tools=str(tmp_path), episodes=1), progress=False)
    message = str(excinfo.value)
    assert "\n" not in message and "stick" in message
