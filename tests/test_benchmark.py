"""keto benchmark: its statistics against hand-computed values, and a tiny run end to end."""

import json

import pytest
from PIL import Image

from keto.benchmark import BenchmarkConfig, cell_stats, compare, comparisons, mcnemar, plan_cells, pooled
from keto.cli import main
from keto.errors import KetoError
from keto.evaluation import EvalConfig, run
from conftest import one_error_line


def _record(episode, success, grasped=True, failure=None):
    return {"episode": episode, "success": success, "grasped": grasped,
            "failure": None if success else (failure or "goal_not_reached"), "seconds": 0.5}


def test_cell_stats_hand_computed():
    # 10 episodes: 6 successes, 2 misses with the tool held, 1 dropped tool, 1 failed grasp
    records = ([_record(i, True) for i in range(6)] + [_record(6, False), _record(7, False)]
               + [_record(8, False, True, "tool_dropped"), _record(9, False, False, "grasp_failed")])
    s = cell_stats(records)
    assert (s["n"], s["successes"], s["rate"]) == (10, 6, 0.6)
    # Wilson 95 % for 6/10: centre (0.6 + 1.921/10) / 1.384 = 0.5722, half 0.3593 / 1.384 = 0.2596
    assert s["ci95"] == pytest.approx([0.3127, 0.8318], abs=1e-4)
    assert (s["grasped"], s["grasp_rate"]) == (9, 0.9)
    assert s["success_given_grasp"] == pytest.approx(6 / 9)
    # the authors' accounting drops the dropped tool and the failed grasp: 6/8
    assert (s["conditional"]["n"], s["conditional"]["successes"], s["conditional"]["rate"]) == (8, 6, 0.75)
    assert s["conditional"]["ci95"] == pytest.approx([0.4093, 0.9285], abs=1e-4)
    assert s["failures"] == {"goal_not_reached": 2, "grasp_failed": 1, "tool_dropped": 1}
    assert s["seconds"] == pytest.approx(5.0)


def test_cell_stats_without_grasps_has_no_conditional_rate():
    s = cell_stats([_record(0, False, False, "grasp_failed")])
    assert s["success_given_grasp"] is None and s["conditional"]["rate"] is None
    assert s["ci95"] == [0.0, pytest.approx(0.7935, abs=1e-4)]


def test_pooled_sums_cells_before_the_interval():
    cells = [{"n": 10, "successes": 6}, {"n": 30, "successes": 30}]
    p = pooled(cells)
    # 36/40, not the mean of 60 % and 100 %
    assert (p["n"], p["successes"], p["rate"]) == (40, 36, 0.9)
    assert p["ci95"] == pytest.approx([0.7695, 0.9604], abs=1e-4)


def test_compare_needs_disjoint_intervals():
    assert compare({"ci95": [0.8, 0.9]}, {"ci95": [0.5, 0.79]}) == "better"
    assert compare({"ci95": [0.5, 0.79]}, {"ci95": [0.8, 0.9]}) == "worse"
    assert compare({"ci95": [0.7, 0.9]}, {"ci95": [0.5, 0.75]}) == "overlap"


def _paired(outcomes):
    return [{"seed": i, "success": bool(x)} for i, x in enumerate(outcomes)]


def test_mcnemar_counts_only_discordant_episodes():
    # 8 episodes only the first method won, 2 only the second, 5 both, 5 neither
    a = _paired([1] * 8 + [0] * 2 + [1] * 5 + [0] * 5)
    b = _paired([0] * 8 + [1] * 2 + [1] * 5 + [0] * 5)
    m = mcnemar(a, b)
    assert (m["only_first"], m["only_second"]) == (8, 2)
    # exact two-sided: 2 * P(X <= 2), X ~ Binomial(10, 1/2) = 2 * (1 + 10 + 45) / 1024
    assert m["p_value"] == pytest.approx(112 / 1024)
    assert mcnemar(a, a)["p_value"] == 1.0
    with pytest.raises(KetoError, match="same episodes"):
        mcnemar(a, a[:-1])


def test_comparisons_pair_keto_with_each_baseline_of_the_same_row():
    def cell(method, test, outcomes):
        s = cell_stats([_record(i, bool(x)) | {"seed": i} for i, x in enumerate(outcomes)])
        return {"kind": "main", "task": "push", "method": method, "train": "all", "test": test, "records":
                [{"seed": i, "success": bool(x)} for i, x in enumerate(outcomes)], **s}

    cells = [cell("keto", "hammer", [1] * 19 + [0]), cell("heuristic", "hammer", [1] * 8 + [0] * 12),
             cell("oracle", "hammer", [1] * 20), cell("keto", "other", [1] * 12 + [0] * 8),
             cell("heuristic", "other", [0] * 2 + [1] * 11 + [0] * 7)]
    got = {(c["test"], c["baseline"]): c for c in comparisons(cells)}
    assert set(got) == {("hammer", "heuristic"), ("other", "heuristic")}  # the oracle is a bound, not a baseline
    # 11 episodes only KETO won, none only the heuristic: p = 2 / 2**11
    assert got["hammer", "heuristic"]["verdict"] == "better"
    assert got["hammer", "heuristic"]["p_value"] == pytest.approx(2 / 2 ** 11)
    assert got["hammer", "heuristic"]["difference"] == pytest.approx(0.55)
    assert got["other", "heuristic"]["verdict"] == "tie"
    assert (got["other", "heuristic"]["keto_only"], got["other", "heuristic"]["baseline_only"]) == (2, 1)


def test_confusion_comparisons_pair_methods_trained_on_the_same_family():
    def cell(method, train, outcomes):
        records = [{"seed": i, "success": bool(x)} for i, x in enumerate(outcomes)]
        return {"kind": "confusion", "task": "reach", "method": method, "train": train, "test": "other",
                "records": records, **cell_stats([_record(i, bool(x)) for i, x in enumerate(outcomes)])}

    cells = [cell("keto", "hammer", [1] * 10), cell("template", "hammer", [0] * 10),
             cell("keto", "other", [1] * 5 + [0] * 5), cell("template", "other", [1] * 5 + [0] * 5)]
    got = {c["train"]: c for c in comparisons(cells, "confusion")}
    assert set(got) == {"hammer", "other"}
    assert got["hammer"]["verdict"] == "better" and got["hammer"]["p_value"] == pytest.approx(2 / 2 ** 10)
    assert got["other"]["verdict"] == "tie" and got["other"]["p_value"] == 1.0
    assert comparisons(cells) == []  # no main-table cells


def test_plan_covers_every_task_family_method_and_the_confusion_cells(tmp_path):
    cfg = BenchmarkConfig(out=tmp_path, tasks=("hammer", "reach"))
    cells = plan_cells(cfg)
    main = [c for c in cells if c.kind == "main"]
    assert len(main) == 2 * 2 * 4
    assert {c.train for c in main if c.method == "heuristic"} == {None}
    assert {c.train for c in main if c.method != "heuristic"} == {"all"}
    conf = [c for c in cells if c.kind == "confusion"]
    assert {(c.task, c.method, c.train, c.test) for c in conf} == {
        (t, m, s, f) for t in ("hammer", "reach") for m in ("keto", "template") for s in ("hammer", "other")
        for f in ("hammer", "other")}
    assert cfg.train_sets() == ["all", "hammer", "other"]
    # the single-family runs may get fewer rounds; the main table's run keeps its own
    cheap = BenchmarkConfig(out=tmp_path, confusion_rounds=1)
    assert (cheap.selfsup("push", "hammer").rounds, cheap.selfsup("push", "all").rounds) == (1, 3)
    assert cheap.selfsup("push", "other").families == ("other",)
    assert BenchmarkConfig(out=tmp_path, methods=("heuristic",), confusion=False).train_sets() == []


@pytest.mark.parametrize("change, message", [
    ({"methods": ("keto", "magic")}, "unknown 'magic'"),
    ({"tasks": ()}, "--tasks is empty"),
    ({"families": ("hammer", "hammer")}, "twice"),
    ({"episodes_per_round": 1}, "--episodes-per-round must be at least 2"),
])
def test_config_rejects_bad_settings(tmp_path, change, message):
    with pytest.raises(KetoError, match=message):
        BenchmarkConfig(out=tmp_path, **change).validate()


TINY = ["benchmark", "--tasks", "push", "--families", "other", "--episodes", "2", "--workers", "1", "--rounds", "1",
        "--episodes-per-round", "4", "--iterations", "10", "--round-eval-episodes", "1", "--quiet"]


def _without_time(records):
    return [{k: v for k, v in r.items() if k not in ("seconds", "timings")} for r in records]


def test_tiny_benchmark_end_to_end_resumes_and_extends(tmp_path, capsys):
    out = tmp_path / "bm"
    assert main(TINY + ["--out", str(out)]) == 0
    assert "report in" in capsys.readouterr().out
    doc = json.loads((out / "results.json").read_text())
    cells = {(c["kind"], c["method"], c["train"], c["test"]): c for c in doc["cells"]}
    assert set(cells) == ({("main", m, "all" if m != "heuristic" else None, "other")
                           for m in ("heuristic", "template", "end-to-end", "keto")}
                          | {("confusion", m, s, "other") for m in ("keto", "template") for s in ("hammer", "other")})
    for c in doc["cells"]:
        assert c["n"] == 2 and len(c["records"]) == 2
        assert c["successes"] == sum(r["success"] for r in c["records"])  # the table is its records
        assert [r["seed"] for r in c["records"]] == [0, 1]  # the same seeds for every method
    assert doc["command"].startswith("keto benchmark --tasks push")
    assert {"keto", "torch", "pybullet", "numpy"} <= set(doc["versions"])
    report = (out / "report.md").read_text()
    assert "| push | test/other |" in report and "Cross-category generalisation" in report
    assert doc["command"] in report
    assert "<table>" in (out / "report.html").read_text()
    for png in ("success_rates.png", "confusion.png"):
        with Image.open(out / png) as im:
            assert im.size[0] > 300 and im.size[1] > 200
    # the learned methods of a task learn from one run's trials
    assert cells["main", "keto", "all", "other"]["checkpoint"].endswith("push-all/model-0")
    assert cells["main", "template", "all", "other"]["checkpoint"].endswith("push-all/templates.npz")
    assert cells["confusion", "keto", "hammer", "other"]["checkpoint"].endswith("push-hammer/model-0")

    # a second run reuses every stage: same numbers, and the timings of the first run are kept
    timings = json.loads((out / "timings.json").read_text())
    assert main(TINY + ["--out", str(out)]) == 0
    again = json.loads((out / "results.json").read_text())
    assert [_without_time(c["records"]) for c in again["cells"]] == [_without_time(c["records"]) for c in doc["cells"]]
    assert json.loads((out / "timings.json").read_text()) == timings

    # more episodes extend the cells with exactly the episodes a fresh run would make
    extended = TINY + ["--out", str(out)]
    extended[extended.index("--episodes") + 1] = "3"
    assert main(extended) == 0
    doc3 = json.loads((out / "results.json").read_text())
    heuristic = next(c for c in doc3["cells"] if c["method"] == "heuristic")
    fresh = run(EvalConfig(task="push", policy="heuristic", tools="test/other", episodes=3), progress=False)
    assert _without_time(heuristic["records"]) == _without_time(fresh["records"])


def test_benchmark_bad_input_is_one_line(tmp_path, capsys):
    assert main(["benchmark", "--methods", "keto,magic", "--out", str(tmp_path / "a")]) == 2
    assert "magic" in one_error_line(capsys)
    blocker = tmp_path / "file"
    blocker.write_text("keep me")
    assert main(["benchmark", "--out", str(blocker)]) == 2
    assert "not a folder" in one_error_line(capsys)
    assert blocker.read_text() == "keep me"
    assert main(["benchmark", "--episodes", "0", "--out", str(tmp_path / "b")]) == 2
    assert "--episodes" in one_error_line(capsys)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
