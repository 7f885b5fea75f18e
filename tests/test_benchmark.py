"""keto benchmark: its statistics against hand-computed values, and a tiny run end to end (own-data
loops, the shared-data ablation, provenance, --verify, a plug-in method)."""

import json
import shutil

import pytest
from PIL import Image

from conftest import one_error_line
from keto.benchmark import (
    BenchmarkConfig,
    cell_stats,
    compare,
    comparisons,
    mcnemar,
    plan_cells,
    pooled,
    slipped,
    tool_touched_every_moved_object,
)
from keto.cli import main
from keto.errors import KetoError
from keto.evaluation import EvalConfig, run
from keto.stats import holm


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


def _cell(method, test, outcomes, kind="main", train="all", task="push"):
    records = [{"seed": i, "success": bool(x)} for i, x in enumerate(outcomes)]
    return {"kind": kind, "task": task, "method": method, "train": train, "test": test, "records": records,
            **cell_stats([_record(i, bool(x)) for i, x in enumerate(outcomes)])}


def test_comparisons_pair_keto_with_each_baseline_of_the_same_row():
    cells = [_cell("keto", "hammer", [1] * 19 + [0]), _cell("heuristic", "hammer", [1] * 8 + [0] * 12),
             _cell("oracle", "hammer", [1] * 20), _cell("keto", "other", [1] * 12 + [0] * 8),
             _cell("heuristic", "other", [0] * 2 + [1] * 11 + [0] * 7)]
    got = {(c["test"], c["baseline"]): c for c in comparisons(cells)}
    assert set(got) == {("hammer", "heuristic"), ("other", "heuristic")}  # the oracle is a bound, not a baseline
    # 11 episodes only KETO won, none only the heuristic: p = 2 / 2**11; Holm over the 2 tests doubles it
    hammer = got["hammer", "heuristic"]
    assert hammer["verdict"] == "better" and hammer["reference"] == "keto"
    assert hammer["p_value"] == pytest.approx(2 / 2 ** 11) and hammer["p_holm"] == pytest.approx(4 / 2 ** 11)
    assert hammer["difference"] == pytest.approx(0.55)
    assert got["other", "heuristic"]["verdict"] == "tie"
    assert (got["other", "heuristic"]["reference_only"], got["other", "heuristic"]["baseline_only"]) == (2, 1)


def test_verdicts_read_the_holm_adjusted_p():
    # alone, 6 episodes only KETO won (p = 2/64 = 0.031) would be significant; beside three ties it is not
    cells = [_cell("keto", "other", [1] * 6 + [0] * 4), _cell("heuristic", "other", [0] * 10)]
    for method in ("template", "end-to-end", "end-to-end-raw"):
        cells.append(_cell(method, "other", [1] * 6 + [0] * 4))
    got = {c["baseline"]: c for c in comparisons(cells)}
    assert got["heuristic"]["p_value"] == pytest.approx(2 / 64)
    assert got["heuristic"]["p_holm"] == pytest.approx(4 * 2 / 64)
    assert got["heuristic"]["verdict"] == "tie"
    alone = comparisons(cells[:2])
    assert alone[0]["verdict"] == "better" and alone[0]["p_holm"] == pytest.approx(2 / 64)


def test_holm_hand_computed():
    # sorted: 0.005 * 4 = 0.02, 0.01 * 3 = 0.03, 0.03 * 2 = 0.06, 0.04 * 1 = 0.04 -> kept non-decreasing: 0.06
    assert holm([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02])
    assert holm([0.5, 0.9]) == [1.0, 1.0]  # capped at 1
    assert holm([0.2]) == [0.2] and holm([]) == []
    with pytest.raises(ValueError):
        holm([1.5])


def test_shared_ablation_is_compared_with_the_baselines_own_cell():
    cells = [_cell("keto", "other", [1] * 10), _cell("template", "other", [0] * 10),
             _cell("template", "other", [1] * 9 + [0], kind="shared")]
    main_pairs, shared_pairs = comparisons(cells, "main"), comparisons(cells, "shared")
    assert [c["baseline_rate"] for c in main_pairs] == [0.0] and main_pairs[0]["verdict"] == "better"
    assert [c["baseline_rate"] for c in shared_pairs] == [0.9] and shared_pairs[0]["verdict"] == "tie"
    assert shared_pairs[0]["kind"] == "shared"


def test_confusion_comparisons_pair_methods_trained_on_the_same_family():
    cells = [_cell("keto", "other", [1] * 10, "confusion", "hammer"),
             _cell("template", "other", [0] * 10, "confusion", "hammer"),
             _cell("keto", "other", [1] * 5 + [0] * 5, "confusion", "other"),
             _cell("template", "other", [1] * 5 + [0] * 5, "confusion", "other")]
    got = {c["train"]: c for c in comparisons(cells, "confusion")}
    assert set(got) == {"hammer", "other"}
    assert got["hammer"]["verdict"] == "better" and got["hammer"]["p_value"] == pytest.approx(2 / 2 ** 10)
    assert got["other"]["verdict"] == "tie" and got["other"]["p_value"] == 1.0
    assert comparisons(cells) == []  # no main-table cells


def test_tool_contact_and_slip_shares_hand_computed():
    won = {"success": True, "grasped": True, "failure": None}
    records = [
        # three cylinders moved 12 mm, 1 mm and 30 mm; the tool touched the first and the third: counts
        won | {"object_moved": [0.012, 0.001, 0.03], "tool_contact_steps": [5, 0, 2], "slip": 0.01, "slip_angle": 3.0},
        # the third moved without the tool (the hand pushed it): does not count; turned 20 degrees: slipped
        won | {"object_moved": [0.012, 0.001, 0.03], "tool_contact_steps": [5, 9, 0], "slip": 0.0, "slip_angle": 20.0},
        # an old record without the measurements is left out of both shares
        won | {"slip": float("nan")},
        {"success": False, "grasped": True, "failure": "goal_not_reached", "object_moved": [0.1], "tool_contact_steps": [0]},
    ]
    assert [tool_touched_every_moved_object(r) for r in records[:3]] == [True, False, None]
    assert [slipped(r) for r in records[:3]] == [False, True, None]
    s = cell_stats(records)
    assert s["tool_contact"] == {"measured": 2, "count": 1, "share": 0.5}
    assert s["slip"] == {"measured": 2, "count": 1, "share": 0.5}
    old = cell_stats([{"success": True, "grasped": True, "failure": None}])
    assert old["tool_contact"]["share"] is None and old["slip"]["share"] is None


def test_plan_covers_every_task_family_method_the_ablation_and_the_confusion_cells(tmp_path):
    cfg = BenchmarkConfig(out=tmp_path, tasks=("hammer", "reach"))
    cells = plan_cells(cfg)
    main_cells = [c for c in cells if c.kind == "main"]
    assert len(main_cells) == 2 * 2 * 5
    assert {c.train for c in main_cells if c.method == "heuristic"} == {None}
    assert {c.train for c in main_cells if c.method != "heuristic"} == {"all"}
    shared = {(c.task, c.method, c.test) for c in cells if c.kind == "shared"}
    assert shared == {(t, m, f) for t in ("hammer", "reach") for m in ("template", "end-to-end", "end-to-end-raw")
                      for f in ("hammer", "other")}
    conf = [c for c in cells if c.kind == "confusion"]
    assert {(c.task, c.method, c.train, c.test) for c in conf} == {
        (t, m, s, f) for t in ("hammer", "reach") for m in ("keto", "template") for s in ("hammer", "other")
        for f in ("hammer", "other")}
    assert cfg.train_sets() == ["all", "hammer", "other"]
    assert cfg.loops("all") == ["template", "end-to-end", "end-to-end-raw", "keto"]
    # every loop of a set shares that set's round 0 and has its own folder for the rest
    ss = {m: cfg.selfsup("push", "all", m) for m in cfg.loops("all")}
    assert len({s.folder(0, "other") for s in ss.values()}) == 1
    assert len({s.folder(1, "other") for s in ss.values()}) == 4
    assert {s.iterations_of(2) for s in ss.values()} == {cfg.last_iterations}
    # the single-family runs may get fewer rounds; the main table's run keeps its own
    cheap = BenchmarkConfig(out=tmp_path, confusion_rounds=1)
    assert (cheap.selfsup("push", "hammer").rounds, cheap.selfsup("push", "all").rounds) == (1, 3)
    assert cheap.selfsup("push", "other").families == ("other",)
    assert BenchmarkConfig(out=tmp_path, methods=("heuristic",), confusion=False).train_sets() == []
    # own data only: no ablation; shared only: the learners leave the main table but the baseline stays
    assert not [c for c in plan_cells(BenchmarkConfig(out=tmp_path, data=("own",))) if c.kind == "shared"]
    only_shared = plan_cells(BenchmarkConfig(out=tmp_path, data=("shared",), confusion=False))
    assert {c.method for c in only_shared if c.kind == "main"} == {"heuristic", "keto"}


@pytest.mark.parametrize("change, message", [
    ({"methods": ("keto", "magic")}, "unknown 'magic'"),
    ({"tasks": ()}, "--tasks is empty"),
    ({"families": ("hammer", "hammer")}, "twice"),
    ({"episodes_per_round": 1}, "--episodes-per-round must be at least 2"),
    ({"data": ("mine",)}, "--data: unknown 'mine'"),
    ({"confusion_methods": ("heuristic",)}, "does not learn"),
    ({"baseline": "magic"}, "--baseline: unknown"),
])
def test_config_rejects_bad_settings(tmp_path, change, message):
    with pytest.raises(KetoError, match=message):
        BenchmarkConfig(out=tmp_path, **change).validate()


# reach: the task whose heuristic round 0 has a success on every train family at these seeds
TINY = ["benchmark", "--tasks", "reach", "--families", "other", "--episodes", "2", "--workers", "1", "--rounds", "1",
        "--episodes-per-round", "4", "--iterations", "10", "--round-eval-episodes", "1", "--quiet"]
LEARNERS = ("template", "end-to-end", "end-to-end-raw", "keto")


def _without_time(records):
    return [{k: v for k, v in r.items() if k not in ("seconds", "timings")} for r in records]


def _policy_of(folder):
    return json.loads((folder / "dataset.json").read_text())["policy"]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """One tiny benchmark of reach on test/other with every default method, made once."""
    out = tmp_path_factory.mktemp("bench") / "bm"
    assert main(TINY + ["--out", str(out)]) == 0
    return out


def test_tiny_benchmark_tables_provenance_and_report(tiny):
    doc = json.loads((tiny / "results.json").read_text())
    cells = {(c["kind"], c["method"], c["train"], c["test"]): c for c in doc["cells"]}
    assert set(cells) == ({("main", m, None if m == "heuristic" else "all", "other") for m in ("heuristic",) + LEARNERS}
                          | {("shared", m, "all", "other") for m in LEARNERS if m != "keto"}
                          | {("confusion", m, s, "other") for m in ("keto", "template") for s in ("hammer", "other")})
    for c in doc["cells"]:
        assert c["n"] == 2 and len(c["records"]) == 2
        assert c["successes"] == sum(r["success"] for r in c["records"])  # the table is its records
        assert [r["seed"] for r in c["records"]] == [0, 1]  # the same seeds for every method
        assert "tool_contact" in c and "slip" in c
    # each table family is Holm-adjusted on its own; verdicts read the adjusted p
    assert {c["baseline"] for c in doc["comparisons"]} == {"heuristic", *LEARNERS} - {"keto"}
    assert {c["baseline"] for c in doc["shared_comparisons"]} == set(LEARNERS) - {"keto"}
    for c in doc["comparisons"] + doc["shared_comparisons"] + doc["confusion_comparisons"]:
        assert c["p_holm"] >= c["p_value"]
    assert doc["command"].startswith("keto benchmark --tasks reach")
    assert {"keto", "torch", "pybullet", "numpy"} <= set(doc["versions"])
    prov = doc["provenance"]
    assert prov["machine"]["cores"] >= 1 and prov["machine"]["cpu"]
    assert "commit" in prov and "dirty" in prov
    assert len(doc["invocations"]) == 1 and doc["invocations"][0]["command"] == doc["command"]
    # every stage was timed by the command: the shared round 0, each loop, each shared fit, each cell
    stages = set(doc["timings"])
    assert {"train/reach-all/round-0", "train/reach-hammer/round-0"} <= stages
    assert {f"train/reach-all/{m}" for m in LEARNERS} <= stages
    assert {"train/reach-all/shared/template", "train/reach-all/shared/end-to-end"} <= stages
    assert {f"cells/{c['task']}/" for c in doc["cells"]} and len([k for k in stages if k.startswith("cells/")]) == 12
    report = (tiny / "report.md").read_text()
    for text in ("| reach | test/other |", "Cross-category generalisation", "Ablation: shared data", "p (Holm)",
                 "How the successes were won", "Provenance", "End-to-End (raw grasp)", doc["command"]):
        assert text in report
    assert "<table>" in (tiny / "report.html").read_text()
    for png in ("success_rates.png", "confusion.png"):
        with Image.open(tiny / png) as im:
            assert im.size[0] > 300 and im.size[1] > 200


def test_tiny_benchmark_shares_round_0_and_fits_the_ablation_to_ketos_trials(tiny):
    doc = json.loads((tiny / "results.json").read_text())
    cells = {(c["kind"], c["method"], c["train"]): c for c in doc["cells"]}
    runs = tiny / "train" / "reach-all"
    # round 0: one heuristic collection for every loop of the set, kept beside the loops
    assert {_policy_of(runs / "data" / f"round-0-{f}") for f in ("hammer", "other")} == {"heuristic"}
    for m in LEARNERS:
        assert not (runs / m / "data").exists()
        assert cells["main", m, "all"]["checkpoint"].startswith(f"train/reach-all/{m}/model-0")
        assert doc["training"][f"reach-all/{m}"]["settings"]["method"] == m
    # the ablation: fitted to KETO's trials; End-to-End raw loads End-to-End's fit there
    assert cells["shared", "template", "all"]["checkpoint"] == "train/reach-all/shared/template/templates.npz"
    assert cells["shared", "end-to-end-raw", "all"]["checkpoint"] == cells["shared", "end-to-end", "all"]["checkpoint"]
    assert cells["confusion", "keto", "hammer"]["checkpoint"] == "train/reach-hammer/keto/model-0"
    # the per-round curves are on the validation tools
    val = json.loads((runs / "keto" / "val-0-other.json").read_text())
    assert val["tools"] == "val/other" and val["policy"] == "keto"


def test_tiny_benchmark_resumes_reruns_changed_cells_and_extends(tiny, tmp_path):
    out = tmp_path / "bm"
    shutil.copytree(tiny, out)
    doc = json.loads((out / "results.json").read_text())
    timings = json.loads((out / "timings.json").read_text())
    assert main(TINY + ["--out", str(out)]) == 0
    again = json.loads((out / "results.json").read_text())
    assert [_without_time(c["records"]) for c in again["cells"]] == [_without_time(c["records"]) for c in doc["cells"]]
    assert json.loads((out / "timings.json").read_text()) == timings  # nothing was redone
    assert len(again["invocations"]) == 2
    # a cell that evaluated another checkpoint is run again, not reused
    cell = out / "cells" / "reach" / "keto-train-all-test-other.json"
    saved = json.loads(cell.read_text())
    cell.write_text(json.dumps({**saved, "checkpoint_digest": "0" * 64}))
    assert main(TINY + ["--out", str(out)]) == 0
    key = "cells/reach/keto-train-all-test-other"
    assert json.loads((out / "timings.json").read_text())[key] > timings[key]
    assert json.loads(cell.read_text())["checkpoint_digest"] == saved["checkpoint_digest"]

    # more episodes extend the cells with exactly the episodes a fresh run would make
    extended = TINY + ["--out", str(out), "--no-confusion", "--data", "own"]
    extended[extended.index("--episodes") + 1] = "3"
    assert main(extended) == 0
    doc3 = json.loads((out / "results.json").read_text())
    heuristic = next(c for c in doc3["cells"] if c["method"] == "heuristic")
    fresh = run(EvalConfig(task="reach", policy="heuristic", tools="test/other", episodes=3), progress=False)
    assert _without_time(heuristic["records"]) == _without_time(fresh["records"])


def test_verify_replays_a_fresh_run_and_finds_a_tampered_record(tiny, tmp_path, capsys):
    assert main(["benchmark", "--verify", "1", str(tiny)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "seed 0" in lines[0] and len(lines) == 1 + 12
    assert all("replayed identically" in line for line in lines[1:])
    out = tmp_path / "bm"
    shutil.copytree(tiny, out)
    cell = out / "cells" / "reach" / "template-train-all-test-other.json"
    saved = json.loads(cell.read_text())
    saved["records"] = [r | {"grasped": not r["grasped"]} for r in saved["records"]]
    cell.write_text(json.dumps(saved))
    assert main(["benchmark", "--verify", "1", str(out)]) == 1
    last = capsys.readouterr().out.splitlines()[-1]
    assert "reach/template-train-all-test-other" in last and "'grasped'" in last and "episode" in last


def test_verify_refuses_a_folder_without_records_or_with_a_missing_checkpoint(tiny, tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["benchmark", "--verify", "2", str(tmp_path / "empty")]) == 2
    assert "no benchmark records" in one_error_line(capsys)
    out = tmp_path / "bm"
    shutil.copytree(tiny, out)
    shutil.rmtree(out / "train" / "reach-all" / "keto" / "model-0")
    assert main(["benchmark", "--verify", "2", str(out)]) == 2
    assert "model-0" in one_error_line(capsys)
    assert main(["benchmark", "--verify", "0", str(tiny)]) == 2
    assert "--verify K" in one_error_line(capsys)




def test_a_plugin_method_runs_through_the_benchmark(toy_methods, tmp_path, capsys):
    out = tmp_path / "bm"
    assert main(["benchmark", "--tasks", "reach", "--families", "other", "--methods", "heuristic,template,toy-learned",
                 "--baseline", "toy-learned", "--data", "own", "--no-confusion", "--episodes", "2", "--workers", "1",
                 "--rounds", "2", "--episodes-per-round", "4", "--iterations", "4", "--round-eval-episodes", "1",
                 "--quiet", "--out", str(out)]) == 0
    assert "toy-learned against the others" in capsys.readouterr().out
    doc = json.loads((out / "results.json").read_text())
    assert [(c["method"], c["n"]) for c in doc["cells"]] == [("heuristic", 2), ("template", 2), ("toy-learned", 2)]
    assert [c["baseline"] for c in doc["comparisons"]] == ["heuristic", "template"]
    runs = out / "train" / "reach-all"
    # own data: one shared heuristic round 0, then each learner collects round 1 with its own checkpoint
    # (the toy's module reaches spawned collector processes) and refits on all of its own trials with the same budget
    assert {_policy_of(runs / "data" / f"round-0-{f}") for f in ("hammer", "other")} == {"heuristic"}
    for m in ("template", "toy-learned"):
        assert {_policy_of(runs / m / "data" / f"round-1-{f}") for f in ("hammer", "other")} == {m}
        assert [p["iterations"] for p in doc["training"][f"reach-all/{m}"]["curve"]] == [4, 6]
    fits = [json.loads((runs / "toy-learned" / f"model-{r}" / "toy.json").read_text()) for r in (0, 1)]
    assert [(f["trials"], f["iterations"]) for f in fits] == [(4, 4), (8, 6)]
    assert fits[1]["warm_start"].endswith("model-0/toy.json")
    assert "Toy (learned)" in (out / "report.md").read_text()
    assert main(["benchmark", "--verify", "2", str(out)]) == 0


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
    assert main(["benchmark"]) == 2
    assert "--out" in one_error_line(capsys)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
