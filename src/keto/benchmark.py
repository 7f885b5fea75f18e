"""The paper's evaluation (Sec. V) as one resumable run: ``keto benchmark``.

Every (task x test tool family x method) cell runs on the held-out test tools with the same
seeds for every method, so the methods meet the same tools in the same drop poses. Which
methods exist, what they are called and whether they learn comes from the method registry
(:mod:`keto.methods`); this module names none of them except in the defaults of its settings.

Main table, own data: every learning method runs its own self-supervised loop
(:mod:`keto.selfsup`). Round 0 is the same heuristic trials for all of them, collected once;
every later round the method collects with its own checkpoint and refits on all of its own
trials with the same budget. Methods that do not learn need no training.

Shared-data ablation (``--data shared``): every other learning method is fitted once to the
baseline's (KETO's) trials, the earlier protocol, with the budget of the baseline's last round.

The cross-category experiment (the paper's confusion matrices) runs the confusion methods'
own loops on one family of training tools only (``hammer`` or ``other``) and tests them on both.

The folder::

    OUT/train/TASK-SET/data/round-0-FAMILY/   the heuristic round 0 shared by the loops of SET
    OUT/train/TASK-SET/METHOD/                METHOD's own loop (a keto selfsup run)
    OUT/train/TASK-all/shared/METHOD/         METHOD fitted to the baseline's trials (ablation)
    OUT/cells/TASK/METHOD-[shared-]train-SET-test-FAMILY.json   one keto evaluate result, with
                               every record and the digests of its settings and checkpoint
    OUT/timings.json           seconds this command spent per stage (kept across resumed runs)
    OUT/invocations.json       every command run in this folder: commit, machine, times
    OUT/results.json           every cell's statistics and records, the comparisons, provenance
    OUT/report.md, report.html the tables, the plots, the protocol and the provenance
    OUT/success_rates.png      grouped bars with 95 % intervals
    OUT/confusion.png          train family x test family per confusion method

Every stage is skipped when its output is complete and current, so rerunning the same command
resumes; a larger ``--episodes`` extends the cells (the new episodes are the ones a fresh run
would make) and more ``--rounds`` extend the loops. A cell whose settings or checkpoint digest
differs from the current ones is run again, never reused. ``keto benchmark --verify K OUT``
replays K episodes of every cell (:mod:`keto.verify`).
"""

from __future__ import annotations

import html
import json
import os
import shlex
import sys
import time
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from keto import __version__
from keto.errors import KetoError
from keto.provenance import StageTimes
from keto.selfsup import FAMILIES, SelfSupConfig
from keto.stats import holm, wilson_interval

TRAIN_SETS = {"all": FAMILIES, "hammer": ("hammer",), "other": ("other",)}
DATA_PROTOCOLS = ("own", "shared")
#: the authors' accounting leaves out episodes that never got to test the keypoints
CONDITIONAL_EXCLUDED = ("grasp_failed", "tool_dropped", "ik_unreachable")
#: an object that moved more than this (m) counts as moved
MOVED_M = 0.005
#: a success whose tool shifted more than this in the hand (m) or turned more (deg) slipped
SLIP_M, SLIP_DEG = 0.02, 15.0
#: the settings of a cell's evaluation that decide its records
CELL_IDENTITY = ("task", "policy", "tools", "seed", "layout", "explore")
#: the table family of each kind of cell: its paired comparisons are Holm-adjusted together
KINDS = ("main", "shared", "confusion")


def _method(name: str):
    from keto.methods import get_method

    return get_method(name)


def label(name: str) -> str:
    """How tables name a method (a method no longer registered keeps its name)."""
    try:
        return _method(name).label or name
    except KetoError:
        return name


def colour(name: str) -> str | None:
    try:
        return _method(name).colour
    except KetoError:
        return None


def _trains(name: str) -> bool:
    return bool(_method(name).trains)


def _privileged(name: str) -> bool:
    try:
        return bool(_method(name).privileged)
    except KetoError:
        return False


@dataclass(frozen=True)
class BenchmarkConfig:
    """What to run.

    Args:
        out: the benchmark folder.
        tasks: tasks to evaluate.
        methods: methods of the main table (registry names; an oracle may be added as the bound).
        families: test tool families.
        episodes: episodes per main-table cell (seeds ``seed .. seed + episodes - 1``).
        data: ``own`` (the main table: each method learns from its own trials), ``shared`` (the
            ablation: the learning methods fitted to the baseline's trials), or both.
        baseline: the method every other one is compared with, and whose trials ``shared`` uses.
        confusion: run the cross-category experiment.
        confusion_methods: the methods of the cross-category experiment (they must learn).
        confusion_episodes: episodes per cross-category cell.
        seed: seed of test episode 0.
        workers: worker processes for collection and evaluation.
        rounds, episodes_per_round, iterations, round_eval_episodes, explore, train_seed: the
            ``keto selfsup`` settings of every loop (see :class:`keto.selfsup.SelfSupConfig`).
        confusion_rounds: rounds of the single-family loops of the cross-category experiment
            (default: ``rounds``).
    """

    out: Path
    tasks: tuple[str, ...] = ("hammer", "push", "reach")
    methods: tuple[str, ...] = ("heuristic", "template", "end-to-end", "end-to-end-raw", "keto")
    families: tuple[str, ...] = FAMILIES
    episodes: int = 200
    data: tuple[str, ...] = DATA_PROTOCOLS
    baseline: str = "keto"
    confusion: bool = True
    confusion_methods: tuple[str, ...] = ("keto", "template")
    confusion_episodes: int = 200
    seed: int = 0
    workers: int = 2
    rounds: int = 3
    episodes_per_round: int = 400
    iterations: int = 2000
    round_eval_episodes: int = 100
    explore: float = 0.2
    train_seed: int = 0
    confusion_rounds: int | None = None

    def validate(self) -> None:
        from keto.methods import method_names
        from keto.tasks import TASKS

        known = tuple(method_names())
        lists = [("--tasks", self.tasks, TASKS), ("--methods", self.methods, known),
                 ("--families", self.families, FAMILIES), ("--data", self.data, DATA_PROTOCOLS)]
        if self.confusion:
            lists.append(("--confusion-methods", self.confusion_methods, known))
        for name, values, allowed in lists:
            if not values:
                raise KetoError(f"{name} is empty")
            unknown = [v for v in values if v not in allowed]
            if unknown:
                raise KetoError(f"{name}: unknown {unknown[0]!r} (expected some of {', '.join(allowed)})")
            if len(set(values)) != len(values):
                raise KetoError(f"{name} names something twice: {','.join(values)}")
        if self.baseline not in known:
            raise KetoError(f"--baseline: unknown {self.baseline!r} (expected one of {', '.join(known)})")
        if self.confusion:
            static = [m for m in self.confusion_methods if not _trains(m)]
            if static:
                raise KetoError(f"--confusion-methods: {static[0]!r} does not learn, so it has no training family")
        for name, value, minimum in (("--episodes", self.episodes, 1), ("--confusion-episodes",
                                     self.confusion_episodes, 1), ("--workers", self.workers, 1),
                                     ("--rounds", self.rounds, 1), ("--episodes-per-round", self.episodes_per_round, 2),
                                     ("--iterations", self.iterations, 1),
                                     ("--round-eval-episodes", self.round_eval_episodes, 1), ("--seed", self.seed, 0)):
            if value < minimum:
                raise KetoError(f"{name} must be at least {minimum}, got {value}")
        if self.confusion_rounds is not None and self.confusion_rounds < 1:
            raise KetoError(f"--confusion-rounds must be at least 1, got {self.confusion_rounds}")
        if not 0.0 <= self.explore <= 1.0:
            raise KetoError(f"--explore must be within [0, 1], got {self.explore}")

    # -- what trains where ----------------------------------------------------------------------
    def learners(self) -> list[str]:
        """The main table's methods that learn from trials."""
        return [m for m in self.methods if _trains(m)]

    def shared_methods(self) -> list[str]:
        """The methods of the shared-data ablation: every learner but the baseline, when the
        baseline (whose trials they are fitted to) is itself a learner of the main table."""
        if "shared" not in self.data or self.baseline not in self.learners():
            return []
        return [m for m in self.learners() if m != self.baseline]

    def loops(self, train_set: str) -> list[str]:
        """The methods with their own self-supervised loop on ``train_set``."""
        if train_set == "all":
            own = self.learners() if "own" in self.data else []
            if self.shared_methods() and self.baseline not in own:
                own.append(self.baseline)
            return own
        return list(self.confusion_methods) if self.confusion else []

    def train_sets(self) -> list[str]:
        sets = ["all"] if self.loops("all") else []
        return sets + (["hammer", "other"] if self.confusion and self.confusion_methods else [])

    def set_dir(self, task: str, train_set: str) -> Path:
        return Path(self.out) / "train" / f"{task}-{train_set}"

    def selfsup(self, task: str, train_set: str, method: str | None = None) -> SelfSupConfig:
        """The loop of ``method`` (default: the baseline) for ``task`` on ``train_set``."""
        method = method or self.baseline
        root = self.set_dir(task, train_set)
        return SelfSupConfig(task=task, out=root / method, method=method, rounds=self.rounds_of(train_set),
                             episodes_per_round=self.episodes_per_round, eval_episodes=self.round_eval_episodes,
                             workers=self.workers, explore=self.explore, iterations=self.iterations,
                             seed=self.train_seed, families=TRAIN_SETS[train_set], bootstrap=root)

    def rounds_of(self, train_set: str) -> int:
        """Self-supervised rounds of the loops on ``train_set``."""
        if train_set == "all" or self.confusion_rounds is None:
            return self.rounds
        return self.confusion_rounds

    @property
    def last_iterations(self) -> int:
        """The budget of a main loop's last round; a shared-data fit gets the same."""
        return self.iterations + (self.rounds - 1) * (self.iterations // 2)


@dataclass(frozen=True)
class Cell:
    """One evaluation: a method, trained on ``train`` (``None``: needs no training), on test/``test``.

    ``kind``: ``main`` (own data), ``shared`` (fitted to the baseline's trials) or ``confusion``.
    """

    kind: str
    task: str
    method: str
    train: str | None
    test: str

    @property
    def data(self) -> str | None:
        if self.train is None:
            return None
        return "shared" if self.kind == "shared" else "own"

    @property
    def stem(self) -> str:
        shared = "shared-" if self.kind == "shared" else ""
        return f"{self.method}-{shared}train-{self.train or 'none'}-test-{self.test}"

    @property
    def name(self) -> str:
        return f"{self.task}/{self.stem}"


def plan_cells(cfg: BenchmarkConfig) -> list[Cell]:
    """Every cell, in the order they run: the main table, the ablation, the cross-category cells.

    With ``--data shared`` only, the main table keeps the methods that do not learn and the
    baseline (the source of the shared trials), so the ablation still has its reference."""
    main_methods = [m for m in cfg.methods if "own" in cfg.data or not _trains(m) or m == cfg.baseline]
    cells = [Cell("main", t, m, "all" if _trains(m) else None, f) for t in cfg.tasks for f in cfg.families
             for m in main_methods]
    cells += [Cell("shared", t, m, "all", f) for t in cfg.tasks for f in cfg.families for m in cfg.shared_methods()]
    if cfg.confusion:
        cells += [Cell("confusion", t, m, s, f) for t in cfg.tasks for m in cfg.confusion_methods
                  for s in ("hammer", "other") for f in cfg.families]
    return cells


# ------------------------------------------------------------------------------------ statistics

def _per_object(value: Any) -> list[float] | None:
    """A per-object measurement as a list (a dict is read in key order, a number is one object)."""
    if value is None:
        return None
    if isinstance(value, dict):
        value = [value[k] for k in sorted(value)]
    if isinstance(value, (int, float)):
        value = [value]
    try:
        return [float(v) for v in value]
    except (TypeError, ValueError):
        return None


def tool_touched_every_moved_object(record: dict[str, Any]) -> bool | None:
    """Whether the tool touched every object that moved more than :data:`MOVED_M` (None when
    the record predates these measurements)."""
    moved = _per_object(record.get("object_moved"))
    touched = _per_object(record.get("tool_contact_steps"))
    if moved is None or touched is None or len(moved) != len(touched):
        return None
    return all(t > 0 for m, t in zip(moved, touched, strict=True) if m > MOVED_M)


def slipped(record: dict[str, Any]) -> bool | None:
    """Whether the tool shifted more than :data:`SLIP_M` or turned more than :data:`SLIP_DEG` in
    the hand (None when the record has neither measurement)."""
    shift, turn = record.get("slip"), record.get("slip_angle")
    values = [(shift, SLIP_M), (turn, SLIP_DEG)]
    known = [(float(v), limit) for v, limit in values if isinstance(v, (int, float)) and np.isfinite(v)]
    if not known:
        return None
    return any(v > limit for v, limit in known)


def _share(successes: list[dict[str, Any]], test) -> dict[str, Any]:
    answers = [test(r) for r in successes]
    measured = [a for a in answers if a is not None]
    count = sum(bool(a) for a in measured)
    return {"measured": len(measured), "count": count, "share": count / len(measured) if measured else None}


def cell_stats(records: list[dict[str, Any]]) -> dict[str, Any]:
    """A cell's numbers from its episode records.

    ``rate`` is unconditional (every episode counts; a dropped tool is a failure); the
    ``conditional`` block is the authors' accounting, which leaves out the episodes that ended
    in :data:`CONDITIONAL_EXCLUDED`. ``tool_contact``: successes where the tool touched every
    object that moved; ``slip``: successes where the tool slipped in the hand (both over the
    successes whose records hold the measurements; ``share`` None when none does).
    """
    n = len(records)
    successes = sum(bool(r["success"]) for r in records)
    grasped = sum(bool(r["grasped"]) for r in records)
    kept = [r for r in records if r["failure"] not in CONDITIONAL_EXCLUDED]
    kept_successes = sum(bool(r["success"]) for r in kept)
    failures: dict[str, int] = {}
    for r in records:
        if r["failure"] is not None:
            failures[r["failure"]] = failures.get(r["failure"], 0) + 1
    won = [r for r in records if r["success"]]
    return {
        "n": n, "successes": successes, "rate": successes / n if n else 0.0, "ci95": list(wilson_interval(successes, n)),
        "grasped": grasped, "grasp_rate": grasped / n if n else 0.0,
        "success_given_grasp": successes / grasped if grasped else None,
        "conditional": {"n": len(kept), "successes": kept_successes,
                        "rate": kept_successes / len(kept) if kept else None,
                        "ci95": list(wilson_interval(kept_successes, len(kept)))},
        "failures": dict(sorted(failures.items())),
        "tool_contact": _share(won, tool_touched_every_moved_object),
        "slip": _share(won, slipped),
        "seconds": float(sum(r.get("seconds", 0.0) for r in records)),
    }


def pooled(cells: Iterable[dict[str, Any]]) -> dict[str, Any]:
    """Successes and episodes summed over cells, with the interval of the pooled rate."""
    cells = list(cells)
    n = sum(c["n"] for c in cells)
    successes = sum(c["successes"] for c in cells)
    return {"n": n, "successes": successes, "rate": successes / n if n else 0.0,
            "ci95": list(wilson_interval(successes, n))}


def compare(a: dict[str, Any], b: dict[str, Any]) -> str:
    """``better``/``worse`` when the 95 % intervals of ``a`` and ``b`` are disjoint, else ``overlap``."""
    if a["ci95"][0] > b["ci95"][1]:
        return "better"
    if a["ci95"][1] < b["ci95"][0]:
        return "worse"
    return "overlap"


def mcnemar(a: list[dict[str, Any]], b: list[dict[str, Any]]) -> dict[str, Any]:
    """Exact McNemar test of two methods run on the same episodes.

    Every method of a cell meets the same tools in the same poses (same seeds), so the fair test
    compares them episode by episode: only the discordant episodes (one succeeded, the other did
    not) carry evidence, and under "no difference" each is a fair coin. Disjoint Wilson intervals
    are a much stricter, unpaired criterion; both are reported.
    """
    from scipy.stats import binomtest

    by_a = {r["seed"]: bool(r["success"]) for r in a}
    by_b = {r["seed"]: bool(r["success"]) for r in b}
    if set(by_a) != set(by_b):
        raise KetoError("a paired comparison needs the same episodes (seeds) for both methods")
    only_a = sum(by_a[k] and not by_b[k] for k in by_a)
    only_b = sum(by_b[k] and not by_a[k] for k in by_a)
    n = only_a + only_b
    p = 1.0 if n == 0 else float(binomtest(only_a, n, 0.5).pvalue)
    return {"only_first": only_a, "only_second": only_b, "p_value": p}


#: the family-wise significance level of the paired tests (Holm within a table)
ALPHA = 0.05


def comparisons(cells: list[dict[str, Any]], kind: str = "main", baseline: str = "keto") -> list[dict[str, Any]]:
    """The baseline method against every other method of the same row (paired, see :func:`mcnemar`),
    Holm-adjusted over the table (``kind``); verdicts read the adjusted p.

    A row of the main and the ablation table is a task and a test family (the ablation's methods
    meet the baseline's main-table cell); a row of the cross-category cells also fixes the
    training family. Privileged methods (an oracle) are bounds, not baselines.
    """
    def row(c: dict[str, Any]) -> tuple:
        return (c["task"], c["test"]) if kind != "confusion" else (c["task"], c["train"], c["test"])

    chosen = [c for c in cells if c["kind"] == kind]
    refs = [c for c in cells if c["kind"] == ("main" if kind == "shared" else kind) and c["method"] == baseline]
    out = []
    for ref in sorted(refs, key=row):
        for c in sorted((c for c in chosen if row(c) == row(ref)), key=lambda c: c["method"]):
            if c is ref or c["method"] == baseline or _privileged(c["method"]):
                continue
            paired = mcnemar(ref["records"], c["records"])
            out.append({"task": ref["task"], "train": c["train"], "test": ref["test"], "kind": kind,
                        "reference": baseline, "baseline": c["method"], "reference_rate": ref["rate"],
                        "baseline_rate": c["rate"], "difference": ref["rate"] - c["rate"],
                        "reference_only": paired["only_first"], "baseline_only": paired["only_second"],
                        "p_value": paired["p_value"], "intervals": compare(ref, c)})
    for c, adjusted in zip(out, holm([c["p_value"] for c in out]), strict=True):
        c["p_holm"] = adjusted
        c["verdict"] = "tie"
        if adjusted < ALPHA:
            c["verdict"] = "better" if c["reference_only"] > c["baseline_only"] else "worse"
    return out


# ------------------------------------------------------------------------------------ running

class Benchmark:
    """Runs (or resumes) a benchmark folder and writes its results and report."""

    def __init__(self, cfg: BenchmarkConfig, command: str | None = None, progress: bool = True,
                 log: Any = print) -> None:
        cfg.validate()
        self.cfg, self.command, self.progress, self.log = cfg, command, progress, log
        self.out = Path(cfg.out)
        self.stages: StageTimes | None = None  # OUT/timings.json, opened by run()
        self.done_here: dict[str, float] = {}  # what this invocation did, and how long it took

    def run(self) -> dict[str, Any]:
        from keto.evaluation import write_json
        from keto.provenance import git_state, machine, versions

        self.out.mkdir(parents=True, exist_ok=True)
        self.stages = StageTimes(self.out / "timings.json")
        begun = time.perf_counter()
        invocation = {"command": self.command, "argv": list(sys.argv), **git_state(), "machine": machine(),
                      "versions": versions(), "started": _now(), "finished": None, "stages": self.done_here}
        invocations = _load_invocations(self.out) + [invocation]
        models: dict[tuple[str, str], dict[str, str]] = {}
        sets = self.cfg.train_sets()
        for i, (task, train_set) in enumerate((t, s) for t in self.cfg.tasks for s in sets):
            self.log(f"[train {i + 1}/{len(self.cfg.tasks) * len(sets)}] {task} on train/{train_set}")
            models[task, train_set] = self._train(task, train_set)
        cells = plan_cells(self.cfg)
        results = []
        for i, cell in enumerate(cells):
            key = cell.method if cell.kind != "shared" else f"shared/{cell.method}"
            checkpoint = None if cell.train is None else models[cell.task, cell.train][key]
            result = self._cell(cell, checkpoint)
            stats = cell_stats(result["records"])
            lo, hi = stats["ci95"]
            self.log(f"[cell {i + 1}/{len(cells)}] {cell.name}: {stats['successes']}/{stats['n']} = "
                     f"{100 * stats['rate']:.1f}% ({100 * lo:.1f}-{100 * hi:.1f}%)")
            results.append({**asdict(cell), "data": cell.data, **stats,
                            "checkpoint": None if checkpoint is None else self._relative(checkpoint),
                            "checkpoint_digest": result["checkpoint_digest"], "wall_seconds": result["wall_seconds"],
                            "records": result["records"]})
        invocation["finished"] = _now()
        invocation["seconds"] = time.perf_counter() - begun
        document = {
            "keto_version": __version__, "command": self.command, "config": _config_dict(self.cfg),
            "provenance": {k: invocation[k] for k in ("commit", "dirty", "machine", "versions", "argv")},
            "versions": invocation["versions"], "started": invocation["started"], "finished": invocation["finished"],
            "invocations": invocations, "timings": self.stages.seconds, "cells": results,
            "comparisons": comparisons(results, "main", self.cfg.baseline),
            "shared_comparisons": comparisons(results, "shared", self.cfg.baseline),
            "confusion_comparisons": comparisons(results, "confusion", self.cfg.baseline),
            "pooled": {m: pooled(c for c in results if c["kind"] == "main" and c["method"] == m)
                       for m in dict.fromkeys(c["method"] for c in results if c["kind"] == "main")},
            "training": {f"{t}-{s}/{m}": _training_summary(self.cfg.selfsup(t, s, m).out)
                         for t, s in models for m in self.cfg.loops(s)},
        }
        write_json(document, self.out / "results.json")
        plot_success_rates(results, self.out / "success_rates.png")
        if any(c["kind"] == "confusion" for c in results):
            plot_confusion(results, self.out / "confusion.png")
        write_report(document, self.out)
        # the report's own writing is the last stage; the invocation log closes after it
        invocation["seconds"] = time.perf_counter() - begun
        write_json(invocations, self.out / "invocations.json")
        return document

    def _relative(self, path: str) -> str:
        try:
            return str(Path(path).resolve().relative_to(self.out.resolve()))
        except ValueError:
            return str(path)

    def _timed(self, key: str, fn) -> Any:
        """Run ``fn`` and add its time under ``key``. Only work actually done is timed: a reused
        stage keeps the time it took when it was made."""
        start = time.perf_counter()
        value = fn()
        self._add_time(key, time.perf_counter() - start)
        return value

    def _add_time(self, key: str, seconds: float) -> None:
        self.stages.add(key, seconds)
        self.done_here[key] = self.done_here.get(key, 0.0) + seconds

    # -- training -------------------------------------------------------------------------------
    def _train(self, task: str, train_set: str) -> dict[str, str]:
        """Every loop of ``task`` on ``train_set`` (and the shared-data fits): method -> checkpoint."""
        from keto.methods import Budget
        from keto.selfsup import collect_round, complete, run_selfsup

        prefix = f"train/{task}-{train_set}"
        loops = self.cfg.loops(train_set)
        first = self.cfg.selfsup(task, train_set, loops[0])
        if not all(complete(first.folder(0, f), first.per_family) for f in first.families):
            # round 0 is the same heuristic trials for every method: collected once, here
            self._timed(f"{prefix}/round-0", lambda: collect_round(first, 0, None, self.progress))
        models: dict[str, str] = {}
        for method in loops:
            ss = self.cfg.selfsup(task, train_set, method)
            timings = Path(ss.out) / "timings.json"
            before = StageTimes(timings).total
            run_selfsup(ss, progress=self.progress)
            spent = StageTimes(timings).total - before  # the loop times the steps it did itself
            if spent > 0:
                self._add_time(f"{prefix}/{method}", spent)
            models[method] = str(_method(method).checkpoint_of(ss.model_dir(ss.rounds - 1)))
        if train_set == "all":
            source = self.cfg.selfsup(task, train_set, self.cfg.baseline)
            folders = source.folders(source.rounds - 1)
            budget = Budget(iterations=self.cfg.last_iterations, seed=self.cfg.train_seed)
            for method in self.cfg.shared_methods():
                m = _method(method)
                # a method that loads another's fit (End-to-End raw) meets the same trials with the
                # same budget here, so the two share one fit; in their own loops their trials differ
                fit_name = getattr(m, "uses_fit_of", None) or method
                m = _method(fit_name) if fit_name != method else m
                where = self.cfg.set_dir(task, train_set) / "shared" / fit_name
                if not m.is_current(task, folders, where, budget):
                    self._timed(f"{prefix}/shared/{fit_name}",
                                lambda m=m, where=where: m.fit(task, folders, where, budget, progress=self.progress))
                models[f"shared/{method}"] = str(m.checkpoint_of(where))
        return models

    # -- evaluation -----------------------------------------------------------------------------
    def _cell(self, cell: Cell, checkpoint: str | None) -> dict[str, Any]:
        from keto.evaluation import EvalConfig, run, summarise, write_json
        from keto.provenance import digest_path

        episodes = self.cfg.episodes if cell.kind != "confusion" else self.cfg.confusion_episodes
        config = EvalConfig(task=cell.task, policy=cell.method, tools=f"test/{cell.test}", episodes=episodes,
                            seed=self.cfg.seed, workers=self.cfg.workers, checkpoint=checkpoint)
        digest = digest_path(checkpoint)
        path = self.out / "cells" / cell.task / f"{cell.stem}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        previous = _load_cell(path, config, digest)
        extra = {"cell": asdict(cell), "checkpoint_rel": None if checkpoint is None else self._relative(checkpoint),
                 "checkpoint_digest": digest, "config_digest": _config_digest(config)}
        if previous is not None and len(previous["records"]) >= episodes:
            return {**summarise(config, previous["records"][:episodes], previous["wall_seconds"]), **extra}
        done = [] if previous is None else previous["records"]
        wall_before = 0.0 if previous is None else previous["wall_seconds"]
        new = self._timed(f"cells/{cell.name}", lambda: run(config, progress=self.progress, start=len(done)))
        result = {**summarise(config, done + new["records"], wall_before + new["wall_seconds"]), **extra}
        write_json(result, path)
        return result


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def _load_invocations(out: Path) -> list[dict[str, Any]]:
    path = out / "invocations.json"
    if not path.exists():
        return []
    try:
        saved = json.loads(path.read_text())
    except ValueError:
        return []
    return saved if isinstance(saved, list) else []


def _config_dict(cfg: BenchmarkConfig) -> dict[str, Any]:
    d = asdict(cfg)
    d["out"] = str(cfg.out)
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


def _config_digest(config) -> str:
    from keto.provenance import digest_json

    return digest_json({k: getattr(config, k) for k in CELL_IDENTITY})


def _load_cell(path: Path, config, digest: str | None) -> dict[str, Any] | None:
    """An earlier result of the same cell, or None. A result of other settings (another seed or
    tool set) or of another checkpoint (its content digest differs) is not reused; the worker
    count and the checkpoint's path do not matter."""
    if not path.exists():
        return None
    try:
        previous = json.loads(path.read_text())
        saved = previous["config"]
        records = previous["records"]
    except (ValueError, KeyError, TypeError):
        return None  # a damaged cell is run again
    same = all(saved.get(k) == getattr(config, k) for k in CELL_IDENTITY)
    if not same or previous.get("config_digest") != _config_digest(config):
        return None
    if previous.get("checkpoint_digest", "absent") != digest:
        return None
    if [r.get("episode") for r in records] != list(range(len(records))):
        return None
    return previous


def _training_summary(run_dir: Path) -> dict[str, Any]:
    curve = run_dir / "curve.json"
    saved = run_dir / "selfsup.json"
    return {"folder": str(run_dir), "curve": json.loads(curve.read_text())["rounds"] if curve.exists() else None,
            "settings": json.loads(saved.read_text()) if saved.exists() else None}


def versions() -> dict[str, str]:
    """The versions that decide the numbers (see :func:`keto.provenance.versions`)."""
    from keto.provenance import versions as _versions

    return _versions()


def command_line(argv: list[str]) -> str:
    """The command as a user would type it again."""
    return shlex.join(["keto", *argv])


# ------------------------------------------------------------------------------------ figures

def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_success_rates(cells: list[dict[str, Any]], path: Path) -> None:
    """One panel per task; per test family a group of bars, one per method, with 95 % intervals."""
    plt = _pyplot()
    main = [c for c in cells if c["kind"] == "main"]
    tasks = list(dict.fromkeys(c["task"] for c in main))
    methods = list(dict.fromkeys(c["method"] for c in main))
    families = list(dict.fromkeys(c["test"] for c in main))
    by = {(c["task"], c["test"], c["method"]): c for c in main}
    fig, axes = plt.subplots(1, len(tasks), figsize=(max(6.0, 3.6 * len(tasks) + 0.6), 3.9), dpi=120, sharey=True,
                             squeeze=False, layout="constrained")
    width = 0.8 / len(methods)
    for ax, task in zip(axes[0], tasks, strict=True):
        for j, method in enumerate(methods):
            xs, ys, errs = [], [], [[], []]
            for i, family in enumerate(families):
                c = by.get((task, family, method))
                if c is None:
                    continue
                xs.append(i + (j - (len(methods) - 1) / 2) * width)
                ys.append(c["rate"])
                errs[0].append(c["rate"] - c["ci95"][0])
                errs[1].append(c["ci95"][1] - c["rate"])
            ax.bar(xs, ys, width * 0.92, yerr=errs, capsize=2, color=colour(method),
                   label=label(method), error_kw={"elinewidth": 0.8})
        ax.set_xticks(range(len(families)))
        ax.set_xticklabels([f"test/{f}" for f in families])
        ax.set_title(task)
        ax.set_ylim(0, 1.05)
        ax.grid(axis="y", alpha=0.3)
    axes[0][0].set_ylabel("task success (95 % interval)")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=len(methods), frameon=False)
    fig.savefig(path)
    plt.close(fig)


def plot_confusion(cells: list[dict[str, Any]], path: Path) -> None:
    """Rows: the confusion methods; columns: tasks; each panel train family x test family."""
    plt = _pyplot()
    conf = [c for c in cells if c["kind"] == "confusion"]
    tasks = list(dict.fromkeys(c["task"] for c in conf))
    methods = list(dict.fromkeys(c["method"] for c in conf))
    families = list(dict.fromkeys(c["test"] for c in conf))
    by = {(c["task"], c["method"], c["train"], c["test"]): c for c in conf}
    fig, axes = plt.subplots(len(methods), len(tasks), figsize=(3.0 * len(tasks) + 1.2, 2.9 * len(methods)),
                             dpi=120, squeeze=False, layout="constrained")
    image = None
    for r, method in enumerate(methods):
        for k, task in enumerate(tasks):
            ax = axes[r][k]
            grid = np.full((2, len(families)), np.nan)
            for i, train in enumerate(("hammer", "other")):
                for j, test in enumerate(families):
                    c = by.get((task, method, train, test))
                    if c is None:
                        continue
                    grid[i, j] = c["rate"]
                    lo, hi = c["ci95"]
                    ax.text(j, i, f"{100 * c['rate']:.0f}%\n{100 * lo:.0f}-{100 * hi:.0f}", ha="center", va="center",
                            fontsize=8, color="white" if c["rate"] < 0.55 else "black")
            image = ax.imshow(grid, vmin=0, vmax=1, cmap="viridis")
            ax.set_xticks(range(len(families)))
            ax.set_xticklabels([f"test/{f}" for f in families], fontsize=8)
            ax.set_yticks([0, 1])
            ax.set_yticklabels(["train/hammer", "train/other"], fontsize=8)
            ax.set_title(f"{label(method)}: {task}", fontsize=9)
    if image is not None:
        fig.colorbar(image, ax=axes, shrink=0.8, label="task success")
    fig.savefig(path)
    plt.close(fig)


# ------------------------------------------------------------------------------------ report

def _pct(rate: float | None) -> str:
    return "-" if rate is None else f"{100 * rate:.1f}%"


def _with_ci(c: dict[str, Any]) -> str:
    lo, hi = c["ci95"]
    return f"{_pct(c['rate'])} [{100 * lo:.1f}, {100 * hi:.1f}]"


class _Doc:
    """A report as blocks, written both as Markdown and as a standalone HTML page."""

    def __init__(self) -> None:
        self.blocks: list[tuple[str, Any]] = []

    def heading(self, text: str, level: int = 2) -> None:
        self.blocks.append(("h", (level, text)))

    def para(self, text: str) -> None:
        self.blocks.append(("p", text))

    def bullets(self, items: list[str]) -> None:
        self.blocks.append(("ul", items))

    def table(self, header: list[str], rows: list[list[str]]) -> None:
        self.blocks.append(("table", (header, rows)))

    def image(self, path: str, alt: str) -> None:
        self.blocks.append(("img", (path, alt)))

    def code(self, text: str) -> None:
        self.blocks.append(("code", text))

    def markdown(self) -> str:
        out = []
        for kind, value in self.blocks:
            if kind == "h":
                out.append("#" * value[0] + " " + value[1])
            elif kind == "p":
                out.append(value)
            elif kind == "ul":
                out.append("\n".join(f"- {item}" for item in value))
            elif kind == "table":
                header, rows = value
                lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
                lines += ["| " + " | ".join(row) + " |" for row in rows]
                out.append("\n".join(lines))
            elif kind == "img":
                out.append(f"![{value[1]}]({value[0]})")
            elif kind == "code":
                out.append(f"```\n{value}\n```")
        return "\n\n".join(out) + "\n"

    def html(self, title: str) -> str:
        def inline(text: str) -> str:  # the report's only inline markup: **bold**
            parts = html.escape(text).split("**")
            return "".join(f"<b>{p}</b>" if i % 2 else p for i, p in enumerate(parts))

        out = [f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>",
               "<style>body{font-family:sans-serif;max-width:1100px;margin:2em auto;line-height:1.4}"
               "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:3px 8px;"
               "text-align:left}th{background:#f3f3f3}img{max-width:100%}pre{background:#f6f6f6;padding:8px;"
               "overflow-x:auto}</style></head><body>"]
        for kind, value in self.blocks:
            if kind == "h":
                out.append(f"<h{value[0]}>{inline(value[1])}</h{value[0]}>")
            elif kind == "p":
                out.append(f"<p>{inline(value)}</p>")
            elif kind == "ul":
                out.append("<ul>" + "".join(f"<li>{inline(i)}</li>" for i in value) + "</ul>")
            elif kind == "table":
                header, rows = value
                out.append("<table><tr>" + "".join(f"<th>{inline(h)}</th>" for h in header) + "</tr>"
                           + "".join("<tr>" + "".join(f"<td>{inline(c)}</td>" for c in row) + "</tr>" for row in rows)
                           + "</table>")
            elif kind == "img":
                out.append(f"<p><img src='{html.escape(value[0])}' alt='{html.escape(value[1])}'></p>")
            elif kind == "code":
                out.append(f"<pre>{html.escape(value)}</pre>")
        out.append("</body></html>")
        return "\n".join(out) + "\n"


def _minutes(seconds: float) -> str:
    return f"{seconds / 60:.1f} min"


def _rate_table(d: _Doc, cells: list[dict[str, Any]], pooled_by: dict[str, Any] | None = None) -> None:
    """Rows: task x test family; columns: methods; the best non-privileged rate of a row in bold."""
    methods = list(dict.fromkeys(c["method"] for c in cells))
    by = {(c["task"], c["test"], c["method"]): c for c in cells}
    rows = []
    for task, test in dict.fromkeys((c["task"], c["test"]) for c in cells):
        row_cells = {m: by[task, test, m] for m in methods if (task, test, m) in by}
        best = max((c["rate"] for m, c in row_cells.items() if not _privileged(m)), default=None)
        row = [task, f"test/{test}"]
        for m in methods:
            c = row_cells.get(m)
            text = "-" if c is None else _with_ci(c)
            row.append(f"**{text}**" if c is not None and not _privileged(m) and c["rate"] == best else text)
        rows.append(row)
    if pooled_by is not None:
        rows.append(["all", "pooled"] + [_with_ci(pooled_by[m]) if m in pooled_by and pooled_by[m]["n"] else "-"
                                         for m in methods])
    d.table(["task", "tools"] + [label(m) for m in methods], rows)


def _comparison_table(d: _Doc, pairs: list[dict[str, Any]], confusion: bool = False) -> None:
    ref = label(pairs[0]["reference"])
    header = ["task"] + (["trained on"] if confusion else []) + ["tools", "method", ref, "method's rate",
                                                                  "difference", f"only {ref} / only method",
                                                                  "p (McNemar)", "p (Holm)", "verdict", "intervals"]
    rows = []
    for c in pairs:
        rows.append([c["task"]] + ([f"train/{c['train']}"] if confusion else []) + [
            f"test/{c['test']}", label(c["baseline"]), _pct(c["reference_rate"]), _pct(c["baseline_rate"]),
            f"{100 * c['difference']:+.1f} points", f"{c['reference_only']} / {c['baseline_only']}",
            f"{c['p_value']:.2g}", f"{c['p_holm']:.2g}", c["verdict"],
            "disjoint" if c["intervals"] != "overlap" else "overlap"])
    d.table(header, rows)
    counts: dict[str, int] = {}
    for c in pairs:
        counts[c["verdict"]] = counts.get(c["verdict"], 0) + 1
    d.para(f"{len(pairs)} comparisons, Holm-adjusted together: "
           + ", ".join(f"{v} {k}" for k, v in sorted(counts.items())) + ".")


def _share_text(block: dict[str, Any] | None) -> str:
    if not block or not block.get("measured"):
        return "n/a"
    return f"{block['count']}/{block['measured']} = {_pct(block['share'])}"


def _kind_label(c: dict[str, Any]) -> str:
    return {"main": "own data", "shared": "shared data", "confusion": "cross-category"}.get(c["kind"], c["kind"])


def build_report(doc_data: dict[str, Any]) -> _Doc:
    """The report of a results document (see :meth:`Benchmark.run`)."""
    cfg = doc_data["config"]
    cells = doc_data["cells"]
    baseline = cfg.get("baseline", "keto")
    main = [c for c in cells if c["kind"] == "main"]
    shared = [c for c in cells if c["kind"] == "shared"]
    conf = [c for c in cells if c["kind"] == "confusion"]
    timings = doc_data.get("timings", {})
    train_s = sum(v for k, v in timings.items() if k.startswith("train/"))
    cell_s = sum(v for k, v in timings.items() if k.startswith("cells/"))
    prov = doc_data.get("provenance", {})
    invocations = doc_data.get("invocations", [])

    d = _Doc()
    d.heading("keto benchmark", 1)
    d.para(f"Task success on held-out test tools, {cfg['episodes']} episodes per cell (seeds {cfg['seed']} to "
           f"{cfg['seed'] + cfg['episodes'] - 1}, the same for every method). Rates are unconditional: every "
           f"episode counts and a dropped tool is a failure. Brackets: Wilson 95 % intervals; **bold**: the best "
           f"method of a row.")
    if doc_data.get("command"):
        d.code(doc_data["command"])
    if prov:
        dirty = {True: " (with uncommitted changes)", False: "", None: ""}[prov.get("dirty")]
        mach = prov.get("machine", {})
        d.para(f"Commit {prov.get('commit') or 'unknown (not a git checkout)'}{dirty}; {mach.get('cpu', '?')}, "
               f"{mach.get('cores', '?')} cores usable. Time measured by the command itself: training "
               f"{_minutes(train_s)}, evaluation {_minutes(cell_s)}, in {len(invocations) or 1} invocation(s) "
               f"(see Provenance). Finished {doc_data['finished']}.")

    if main:
        d.heading("Task success (each method learns from its own trials)")
        _rate_table(d, main, doc_data.get("pooled"))
        d.image("success_rates.png", "task success per method, task and tool family")
    if doc_data.get("comparisons"):
        d.heading(f"{label(baseline)} against each method")
        d.para(f"Every method met the same episodes, so the test is paired: an exact McNemar test on the "
               f"episodes where exactly one of the two succeeded. The p values of a table are Holm-adjusted "
               f"together; better / worse: adjusted p < {ALPHA}; tie: not significant. The last column says "
               f"whether the two Wilson intervals are also disjoint (a stricter, unpaired criterion).")
        _comparison_table(d, doc_data["comparisons"])

    if shared:
        d.heading("Ablation: shared data")
        d.para(f"The learning methods fitted once to {label(baseline)}'s own trials (all its rounds) for "
               f"{cfg['iterations'] + (cfg['rounds'] - 1) * (cfg['iterations'] // 2)} iterations, the budget of its "
               f"last round: the protocol before each method had its own loop. {label(baseline)}'s column is its "
               f"main-table cell.")
        ref = [c for c in main if c["method"] == baseline]
        _rate_table(d, ref + shared)
        if doc_data.get("shared_comparisons"):
            _comparison_table(d, doc_data["shared_comparisons"])

    if conf:
        d.heading("Cross-category generalisation")
        rounds = cfg.get("confusion_rounds") or cfg["rounds"]
        d.para(f"Each method's own loop on one family of training tools only ({rounds} self-supervised rounds of "
               f"{cfg['episodes_per_round']} trials, all on that family), tested on both test families "
               f"({cfg['confusion_episodes']} episodes per cell). The diagonal is in-category; off the diagonal the "
               f"test tools belong to a family the method never saw.")
        cby = {(c["task"], c["method"], c["train"], c["test"]): c for c in conf}
        ctests = list(dict.fromkeys(c["test"] for c in conf))
        rows = []
        for task in dict.fromkeys(c["task"] for c in conf):
            for method in dict.fromkeys(c["method"] for c in conf):
                for train in ("hammer", "other"):
                    if not any((task, method, train, t) in cby for t in ctests):
                        continue
                    rows.append([task, label(method), f"train/{train}"] +
                                [_with_ci(cby[task, method, train, t]) if (task, method, train, t) in cby else "-"
                                 for t in ctests])
        d.table(["task", "method", "trained on"] + [f"test/{t}" for t in ctests], rows)
        d.image("confusion.png", "train family x test family success per method")
        if doc_data.get("confusion_comparisons"):
            d.para("Methods with the same training tools, on the same episodes:")
            _comparison_table(d, doc_data["confusion_comparisons"], confusion=True)

    d.heading("How the successes were won")
    d.para(f"Tool contact: successes in which the tool touched every task object that moved more than "
           f"{1000 * MOVED_M:.0f} mm. Slip: successes in which the tool shifted more than {100 * SLIP_M:.0f} cm or "
           f"turned more than {SLIP_DEG:.0f} degrees in the hand (the success definition is the paper's and does "
           f"not look at slip). n/a: the records predate these measurements.")
    d.table(["task", "tools", "method", "data", "trained on", "successes", "tool touched every moved object",
             "slipped"],
            [[c["task"], f"test/{c['test']}", label(c["method"]), _kind_label(c), c["train"] or "-",
              str(c["successes"]), _share_text(c.get("tool_contact")), _share_text(c.get("slip"))] for c in cells])

    d.heading("Grasps and the authors' accounting")
    d.para("Grasp rate: the tool was lifted; success given a held grasp: successes over grasped episodes. "
           "Conditional: the authors' code left out episodes that never tested the keypoints (here "
           + ", ".join(CONDITIONAL_EXCLUDED) + "); shown for comparison only.")
    d.table(["task", "tools", "method", "data", "trained on", "unconditional", "grasp rate", "success given grasp",
             "conditional"],
            [[c["task"], f"test/{c['test']}", label(c["method"]), _kind_label(c), c["train"] or "-",
              f"{c['successes']}/{c['n']} = {_pct(c['rate'])}", _pct(c["grasp_rate"]), _pct(c["success_given_grasp"]),
              f"{c['conditional']['successes']}/{c['conditional']['n']} = {_pct(c['conditional']['rate'])}"]
             for c in cells])

    d.heading("Failure reasons")
    d.table(["task", "tools", "method", "data", "trained on", "failures"],
            [[c["task"], f"test/{c['test']}", label(c["method"]), _kind_label(c), c["train"] or "-",
              ", ".join(f"{k} {v}" for k, v in c["failures"].items()) or "-"] for c in cells])

    d.heading("Training")
    d.para(f"Every learning method runs its own `keto selfsup` loop: {cfg['rounds']} rounds of "
           f"{cfg['episodes_per_round']} trials; round 0 is the same heuristic trials for every method (collected "
           f"once), every later round the method collects with its own checkpoint (explore {cfg['explore']}) and "
           f"refits on all of its own trials with the same budget ({cfg['iterations']} iterations in round 0, "
           f"half as many more in each later round, warm-started). The curves evaluate each round on the "
           f"validation tools (val/hammer, val/other), never on the test tools.")
    trows = []
    for name, t in doc_data["training"].items():
        last = (t["curve"] or [{}])[-1]
        rates = ", ".join(f"val/{f} {_pct(last[f]['success_rate'])}" for f in FAMILIES if f in last)
        key = f"train/{name}"
        trows.append([name, str(last.get("trials", "-")), rates or "-",
                      _minutes(timings[key]) if key in timings else "-"])
    d.table(["loop", "trials", "last round on the validation tools", "fitting and collecting time"], trows)

    d.heading("Protocol")
    d.bullets([
        "Tools: built-in sets train/hammer and train/other for learning, val/hammer and val/other (100 each) for "
        "the per-round curves and any choice of settings, test/hammer and test/other for every reported rate; all "
        "from disjoint random streams.",
        "Episode i of a cell: env seed SEED + i, tool i mod the set's size; the world is rebuilt at every reset, so "
        "a cell is a deterministic function of its settings and checkpoint (`keto benchmark --verify K OUT` "
        "replays K episodes of every cell).",
        "Success: the task's goal is reached by the tool, no robot contact with the task's objects, no toppled "
        "object, and the tool is still held after a final lift. See docs/PROTOCOL.md.",
    ])

    d.heading("Provenance")
    if invocations:
        d.para("Every invocation of the command in this folder (a resumed run adds one); stages a later "
               "invocation reused kept the time they took when they were made.")
        d.table(["started", "finished", "commit", "dirty", "CPU", "cores", "work done (s)", "command"],
                [[i.get("started") or "-", i.get("finished") or "-", (i.get("commit") or "?")[:12],
                  {True: "yes", False: "no"}.get(i.get("dirty"), "?"), i.get("machine", {}).get("cpu", "?"),
                  str(i.get("machine", {}).get("cores", "?")), f"{sum(i.get('stages', {}).values()):.1f}",
                  f"`{i.get('command') or '-'}`"] for i in invocations])
    if timings:
        d.para(f"Stage times, measured by the command (total {_minutes(sum(timings.values()))}):")
        d.table(["stage", "seconds"], [[k, f"{v:.1f}"] for k, v in sorted(timings.items())])
    d.heading("Versions", 3)
    d.table(["package", "version"], [[k, v] for k, v in doc_data["versions"].items()])
    return d


def write_report(doc_data: dict[str, Any], out: Path) -> None:
    doc = build_report(doc_data)
    for name, text in (("report.md", doc.markdown()), ("report.html", doc.html("keto benchmark"))):
        tmp = out / (name + ".tmp")
        tmp.write_text(text)
        os.replace(tmp, out / name)


def run_benchmark(cfg: BenchmarkConfig, command: str | None = None, progress: bool = True) -> dict[str, Any]:
    """Run (or resume) the benchmark of ``cfg``; returns the results document."""
    return Benchmark(cfg, command=command, progress=progress).run()
