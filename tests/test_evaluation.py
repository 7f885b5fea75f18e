"""Evaluation: the Wilson interval, result aggregation, workers, episode seeding and replays."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from keto.errors import KetoError
from keto.evaluation import EvalConfig, policy_rng, run, run_episode, summarise, write_json
from keto.stats import wilson_interval

Z95 = 1.959963984540054  # the 97.5 % quantile of the standard normal
Z2 = Z95 * Z95  # 3.841458820694124


def replayable(records: list[dict]) -> list[dict]:
    """Records without their wall-clock fields, which differ from run to run."""
    return [{k: v for k, v in r.items() if k not in ("seconds", "timings")} for r in records]


# ------------------------------------------------------------------------------------- Wilson

def test_wilson_zero_successes():
    # phat = 0: centre = half = (z^2 / 2n) / (1 + z^2 / n), so the interval is [0, (z^2 / n) / (1 + z^2 / n)]
    upper = (Z2 / 10) / (1 + Z2 / 10)
    lo, hi = wilson_interval(0, 10)
    assert lo == pytest.approx(0.0, abs=1e-4)
    assert hi == pytest.approx(upper, abs=1e-4)
    assert hi == pytest.approx(0.2775, abs=1e-4)


def test_wilson_all_successes():
    lower = 1 - (Z2 / 10) / (1 + Z2 / 10)
    lo, hi = wilson_interval(10, 10)
    assert lo == pytest.approx(lower, abs=1e-4)
    assert lo == pytest.approx(0.7225, abs=1e-4)
    assert hi == pytest.approx(1.0, abs=1e-4)


def test_wilson_half():
    # phat = 1/2: centre 1/2, half = z sqrt(1/4n + z^2/4n^2) / (1 + z^2/n)
    half = Z95 * math.sqrt(0.25 / 10 + Z2 / (4 * 10 * 10)) / (1 + Z2 / 10)
    lo, hi = wilson_interval(5, 10)
    assert lo == pytest.approx(0.5 - half, abs=1e-4)
    assert hi == pytest.approx(0.5 + half, abs=1e-4)
    assert (lo, hi) == pytest.approx((0.2366, 0.7634), abs=1e-4)


def test_wilson_81_of_100():
    phat, n = 0.81, 100
    denom = 1 + Z2 / n  # 1.03841458820694
    centre = (phat + Z2 / (2 * n)) / denom  # 0.79853...
    half = Z95 * math.sqrt(phat * (1 - phat) / n + Z2 / (4 * n * n)) / denom  # 0.07632...
    lo, hi = wilson_interval(81, 100)
    assert lo == pytest.approx(centre - half, abs=1e-4)
    assert hi == pytest.approx(centre + half, abs=1e-4)
    assert (lo, hi) == pytest.approx((0.7222, 0.8749), abs=1e-4)


def test_wilson_edge_cases():
    assert wilson_interval(0, 0) == (0.0, 1.0)
    for successes, trials in ((-1, 10), (11, 10), (0, -1), (1, 0)):
        with pytest.raises(ValueError):
            wilson_interval(successes, trials)
    # a wider z gives a wider interval
    assert wilson_interval(5, 10, z=2.576)[0] < wilson_interval(5, 10)[0]


@given(n=st.integers(1, 2000), data=st.data())
def test_wilson_solves_the_score_equation(n, data):
    """The bounds are the roots of (phat - p)^2 = z^2 p (1 - p) / n, and contain phat."""
    k = data.draw(st.integers(0, n))
    phat = k / n
    a, b, c = 1 + Z2 / n, -(2 * phat + Z2 / n), phat * phat
    root = math.sqrt(max(b * b - 4 * a * c, 0.0))
    lo, hi = wilson_interval(k, n)
    # (rounding may leave 0/n's lower bound a few ulps above 0, and n/n's upper bound below 1)
    assert 0.0 <= lo <= phat + 1e-12 and phat - 1e-12 <= hi <= 1.0
    assert lo == pytest.approx((-b - root) / (2 * a), abs=1e-9)
    assert hi == pytest.approx((-b + root) / (2 * a), abs=1e-9)


# ---------------------------------------------------------------------------------- summarise

def _record(i, success, grasped, failure, seconds, timings=None):
    return {"episode": i, "seed": i, "tool": f"t{i % 2}", "success": success, "grasped": grasped,
            "failure": failure, "seconds": seconds, "timings": timings or {}}


def test_summarise_aggregates_records():
    config = EvalConfig(task="push", policy="random", tools="test/other", episodes=5, seed=3, workers=2)
    records = [
        _record(0, True, True, None, 1.0, {"physics": 0.5, "ik": 0.1}),
        _record(1, False, True, "task_failed", 2.0, {"physics": 1.5}),
        _record(2, False, False, "grasp_failed", 3.0, {"physics": 1.0, "ik": 0.3}),
        _record(3, True, True, None, 4.0),
        _record(4, False, False, "grasp_failed", 5.0),
    ]
    result = summarise(config, records, wall=2.5)
    assert (result["task"], result["policy"], result["tools"], result["layout"]) == ("push", "random", "test/other",
                                                                                     "fixed")
    assert result["config"]["seed"] == 3 and result["seed"] == 3 and result["workers"] == 2
    assert result["episodes"] == 5
    assert result["successes"] == 2
    assert result["success_rate"] == pytest.approx(0.4)
    assert result["grasp_success_rate"] == pytest.approx(0.6)
    assert result["success_given_grasp"] == pytest.approx(2 / 3)
    assert result["failures"] == {"task_failed": 1, "grasp_failed": 2}
    assert list(result["ci95"]) == pytest.approx(list(wilson_interval(2, 5)))
    assert result["wall_seconds"] == 2.5
    assert result["episodes_per_second"] == pytest.approx(2.0)
    assert result["mean_episode_seconds"] == pytest.approx(3.0)
    # a timing an episode did not report counts as zero
    assert result["mean_timings"] == pytest.approx({"physics": 0.6, "ik": 0.08})
    assert result["records"] == records


def test_summarise_edge_cases():
    config = EvalConfig(episodes=1)
    empty = summarise(config, [], wall=0.0)
    assert empty["episodes"] == 0 and empty["successes"] == 0
    assert empty["success_rate"] == 0.0 and empty["grasp_success_rate"] == 0.0
    assert list(empty["ci95"]) == [0.0, 1.0] and empty["episodes_per_second"] == 0.0
    assert empty["failures"] == {} and empty["mean_episode_seconds"] == 0.0
    none_grasped = summarise(config, [_record(0, False, False, "ik_unreachable", 0.5)], wall=0.5)
    assert none_grasped["success_given_grasp"] == 0.0
    assert none_grasped["failures"] == {"ik_unreachable": 1}


def test_write_json_round_trips_numpy_values(tmp_path):
    path = tmp_path / "result.json"
    path.write_text("old")
    result = {"a": np.float64(0.25), "b": np.arange(3), "c": [np.int64(2), np.bool_(True)], "d": None}
    write_json(result, path)
    assert json.loads(path.read_text()) == {"a": 0.25, "b": [0, 1, 2], "c": [2, True], "d": None}
    assert [p.name for p in tmp_path.iterdir()] == ["result.json"]  # no temporary file left behind


# -------------------------------------------------------------------------------------- runs

@pytest.mark.parametrize("config", [
    EvalConfig(task="nope", episodes=1),
    EvalConfig(policy="nope", episodes=1),
    EvalConfig(layout="nope", episodes=1),
    EvalConfig(episodes=0),
    EvalConfig(episodes=1, workers=0),
    EvalConfig(episodes=1, seed=-1),
    EvalConfig(tools="test/nope", episodes=1),
], ids=["task", "policy", "layout", "episodes", "workers", "seed", "tools"])
def test_run_rejects_bad_configs(config):
    with pytest.raises(KetoError) as excinfo:
        run(config, progress=False)
    assert "\n" not in str(excinfo.value)


@pytest.mark.parametrize("config", [
    EvalConfig(task="hammer", policy="noop", episodes=4),
    EvalConfig(task="push", policy="oracle", episodes=2),
], ids=["noop-hammer", "oracle-push"])
def test_workers_give_the_same_records(config):
    serial = run(config, progress=False)
    parallel = run(EvalConfig(**{**config.__dict__, "workers": 2}), progress=False)
    assert parallel["workers"] == 2 and parallel["episodes"] == config.episodes
    assert replayable(parallel["records"]) == replayable(serial["records"])
    for key in ("successes", "success_rate", "ci95", "grasp_success_rate", "failures"):
        assert parallel[key] == serial[key], key
    assert [r["episode"] for r in parallel["records"]] == list(range(config.episodes))


@pytest.fixture(scope="module")
def push_run():
    config = EvalConfig(task="push", policy="oracle", tools="test/hammer:2", episodes=3, seed=5)
    return config, run(config, progress=False)


def test_episode_seeds_and_tools(push_run):
    config, result = push_run
    records = result["records"]
    assert [r["episode"] for r in records] == [0, 1, 2]
    assert [r["seed"] for r in records] == [5, 6, 7]
    # tool i mod len(tools): two tools, so the third episode uses the first tool again
    assert [r["tool"] for r in records] == ["test/hammer/0000", "test/hammer/0001", "test/hammer/0000"]
    for r in records:
        assert set(r) >= {"episode", "seed", "tool", "success", "grasped", "failure", "seconds", "timings"}
        assert isinstance(r["success"], bool) and isinstance(r["grasped"], bool)
    assert result["successes"] == sum(r["success"] for r in records)
    json.dumps(result)  # plain JSON values only


def test_run_episode_replays_one_episode_of_a_run(push_run):
    config, result = push_run
    for index in (2, 0):
        alone = run_episode(config, index)
        assert replayable([alone]) == replayable([result["records"][index]])


def test_policy_rng_is_per_episode_and_separate_from_the_world():
    a, b = policy_rng(3).random(4), policy_rng(3).random(4)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(policy_rng(3).random(4), policy_rng(4).random(4))
    # not the world's stream for the same seed
    assert not np.array_equal(policy_rng(3).random(4), np.random.default_rng(3).random(4))
