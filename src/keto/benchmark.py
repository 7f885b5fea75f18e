"""The paper's evaluation (Sec. V) as one resumable run: ``keto benchmark``.

Every (task x test tool family x method) cell runs on the held-out test tools with the same
seeds for every method, so the methods meet the same tools in the same drop poses. The learned
methods are trained first, on the same self-supervised trials:

- ``keto``: the last model of a ``keto selfsup`` run (heuristic bootstrap, then model rounds);
- ``template``: the successful trials of that same run as the template library;
- ``end-to-end``: an action CVAE + evaluator trained on the same trials, for as many iterations
  as KETO's last round (the same budget);
- ``heuristic`` and ``oracle``: no training.

The cross-category experiment (the paper's confusion matrices) trains KETO and Template on one
family of training tools only (``hammer`` or ``other``) and tests them on both families.

The folder::

    OUT/train/TASK-SET/        a keto selfsup run (SET: all, hammer or other) with
        templates.npz          its template library
        end-to-end/            the End-to-End model (SET = all)
    OUT/cells/TASK/METHOD-train-SET-test-FAMILY.json   one keto evaluate result with every record
    OUT/timings.json           seconds spent per stage (kept across resumed runs)
    OUT/results.json           every cell's statistics and records, the comparisons, versions
    OUT/report.md, report.html the table, the plots, the protocol, the versions and the command
    OUT/success_rates.png      grouped bars with 95 % intervals
    OUT/confusion.png          train family x test family, for KETO and Template

Every stage is skipped when its output is complete, so rerunning the same command resumes; a
larger ``--episodes`` extends the cells (the new episodes are the ones a fresh run would make)
and more ``--rounds`` extend the training runs. A ``TASK-SET`` folder may also be a link to an
earlier ``keto selfsup`` run with the same settings, which is then reused.
"""

from __future__ import annotations

import html
import json
import os
import platform
import time
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from keto import __version__
from keto.errors import KetoError
from keto.selfsup import FAMILIES, SelfSupConfig
from keto.stats import wilson_interval

METHODS = ("heuristic", "template", "end-to-end", "keto")
KNOWN_METHODS = ("oracle", "heuristic", "template", "end-to-end", "keto", "noop", "random")
TRAINED = ("template", "end-to-end", "keto")
CONFUSION_METHODS = ("keto", "template")
TRAIN_SETS = {"all": FAMILIES, "hammer": ("hammer",), "other": ("other",)}
#: the authors' accounting leaves out episodes that never got to test the keypoints
CONDITIONAL_EXCLUDED = ("grasp_failed", "tool_dropped", "ik_unreachable")
LABELS = {"oracle": "Oracle", "heuristic": "Heuristic", "template": "Template", "end-to-end": "End-to-End",
          "keto": "KETO", "noop": "No-op", "random": "Random"}
COLOURS = {"oracle": "0.75", "heuristic": "tab:gray", "template": "tab:green", "end-to-end": "tab:orange",
           "keto": "tab:blue", "noop": "0.9", "random": "0.6"}


@dataclass(frozen=True)
class BenchmarkConfig:
    """What to run.

    Args:
        out: the benchmark folder.
        tasks: tasks to evaluate.
        methods: methods of the main table (``oracle`` may be added as the upper bound).
        families: test tool families.
        episodes: episodes per main-table cell (seeds ``seed .. seed + episodes - 1``).
        confusion: run the cross-category experiment (KETO and Template per training family).
        confusion_episodes: episodes per cross-category cell.
        seed: seed of test episode 0.
        workers: worker processes for collection and evaluation.
        rounds, episodes_per_round, iterations, round_eval_episodes, explore, train_seed: the
            ``keto selfsup`` settings of every training run (see :class:`keto.selfsup.SelfSupConfig`).
        confusion_rounds: rounds of the single-family runs of the cross-category experiment
            (default: ``rounds``); fewer makes the experiment cheaper, and its models then have
            less training than the main table's.
    """

    out: Path
    tasks: tuple[str, ...] = ("hammer", "push", "reach")
    methods: tuple[str, ...] = METHODS
    families: tuple[str, ...] = FAMILIES
    episodes: int = 200
    confusion: bool = True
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
        from keto.tasks import TASKS

        for name, values, known in (("--tasks", self.tasks, TASKS), ("--methods", self.methods, KNOWN_METHODS),
                                    ("--families", self.families, FAMILIES)):
            if not values:
                raise KetoError(f"{name} is empty")
            unknown = [v for v in values if v not in known]
            if unknown:
                raise KetoError(f"{name}: unknown {unknown[0]!r} (expected some of {', '.join(known)})")
            if len(set(values)) != len(values):
                raise KetoError(f"{name} names something twice: {','.join(values)}")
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

    def selfsup(self, task: str, train_set: str) -> SelfSupConfig:
        """The training run of ``task`` on the training families of ``train_set``."""
        return SelfSupConfig(task=task, out=self.out / "train" / f"{task}-{train_set}", rounds=self.rounds_of(train_set),
                             episodes_per_round=self.episodes_per_round, eval_episodes=self.round_eval_episodes,
                             workers=self.workers, explore=self.explore, iterations=self.iterations,
                             seed=self.train_seed, families=TRAIN_SETS[train_set])

    def rounds_of(self, train_set: str) -> int:
        """Self-supervised rounds of the training run on ``train_set``."""
        if train_set == "all" or self.confusion_rounds is None:
            return self.rounds
        return self.confusion_rounds

    @property
    def end_to_end_iterations(self) -> int:
        """KETO's last round trains for this many iterations on all trials; End-to-End gets the same."""
        return self.iterations + (self.rounds - 1) * (self.iterations // 2)

    def train_sets(self) -> list[str]:
        sets = ["all"] if any(m in TRAINED for m in self.methods) else []
        return sets + (["hammer", "other"] if self.confusion else [])


@dataclass(frozen=True)
class Cell:
    """One evaluation: a method, trained on ``train`` (``None``: needs no training), on test/``test``."""

    kind: str  # "main" or "confusion"
    task: str
    method: str
    train: str | None
    test: str

    @property
    def name(self) -> str:
        return f"{self.task}/{self.method}-train-{self.train or 'none'}-test-{self.test}"


def plan_cells(cfg: BenchmarkConfig) -> list[Cell]:
    """Every cell, in the order they run: the main table first, then the cross-category cells."""
    cells = [Cell("main", t, m, "all" if m in TRAINED else None, f) for t in cfg.tasks for f in cfg.families
             for m in cfg.methods]
    if cfg.confusion:
        cells += [Cell("confusion", t, m, s, f) for t in cfg.tasks for m in CONFUSION_METHODS
                  for s in ("hammer", "other") for f in cfg.families]
    return cells


# ------------------------------------------------------------------------------------ statistics

def cell_stats(records: list[dict[str, Any]]) -> dict[str, Any]:
    """A cell's numbers from its episode records.

    ``rate`` is unconditional (every episode counts; a dropped tool is a failure); the
    ``conditional`` block is the authors' accounting, which leaves out the episodes that ended
    in :data:`CONDITIONAL_EXCLUDED`.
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
    return {
        "n": n, "successes": successes, "rate": successes / n if n else 0.0, "ci95": list(wilson_interval(successes, n)),
        "grasped": grasped, "grasp_rate": grasped / n if n else 0.0,
        "success_given_grasp": successes / grasped if grasped else None,
        "conditional": {"n": len(kept), "successes": kept_successes,
                        "rate": kept_successes / len(kept) if kept else None,
                        "ci95": list(wilson_interval(kept_successes, len(kept)))},
        "failures": dict(sorted(failures.items())),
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


#: the significance level of the paired test
ALPHA = 0.05


def comparisons(cells: list[dict[str, Any]], kind: str = "main") -> list[dict[str, Any]]:
    """KETO against every other method of the same row (paired, see :func:`mcnemar`).

    A row of the main table is a task and a test family; a row of the cross-category cells
    also fixes the training family, so KETO and Template trained on the same tools meet.
    """
    def row(c: dict[str, Any]) -> tuple:
        return (c["task"], c["test"]) if kind == "main" else (c["task"], c["train"], c["test"])

    chosen = [c for c in cells if c["kind"] == kind]
    out = []
    for keto in sorted((c for c in chosen if c["method"] == "keto"), key=row):
        for c in sorted((c for c in chosen if row(c) == row(keto)), key=lambda c: c["method"]):
            if c["method"] in ("keto", "oracle"):
                continue
            paired = mcnemar(keto["records"], c["records"])
            verdict = "tie"
            if paired["p_value"] < ALPHA:
                verdict = "better" if paired["only_first"] > paired["only_second"] else "worse"
            out.append({"task": keto["task"], "train": keto["train"], "test": keto["test"], "baseline": c["method"],
                        "keto": keto["rate"], "baseline_rate": c["rate"], "difference": keto["rate"] - c["rate"],
                        "keto_only": paired["only_first"], "baseline_only": paired["only_second"],
                        "p_value": paired["p_value"], "verdict": verdict, "intervals": compare(keto, c)})
    return out


# ------------------------------------------------------------------------------------ running

class Benchmark:
    """Runs (or resumes) a benchmark folder and writes its results and report."""

    def __init__(self, cfg: BenchmarkConfig, command: str | None = None, progress: bool = True,
                 log: Any = print) -> None:
        cfg.validate()
        self.cfg, self.command, self.progress, self.log = cfg, command, progress, log
        self.out = Path(cfg.out)
        self.timings_path = self.out / "timings.json"
        self.timings: dict[str, float] = {}

    def run(self) -> dict[str, Any]:
        from keto.evaluation import write_json

        self.out.mkdir(parents=True, exist_ok=True)
        if self.timings_path.exists():
            self.timings = json.loads(self.timings_path.read_text())
        started = datetime.now(timezone.utc).isoformat(timespec="seconds")
        models: dict[tuple[str, str], dict[str, str]] = {}
        sets = self.cfg.train_sets()
        for i, (task, train_set) in enumerate((t, s) for t in self.cfg.tasks for s in sets):
            self.log(f"[train {i + 1}/{len(self.cfg.tasks) * len(sets)}] {task} on train/{train_set}")
            models[task, train_set] = self._train(task, train_set)
        cells = plan_cells(self.cfg)
        results = []
        for i, cell in enumerate(cells):
            checkpoint = None if cell.train is None else models[cell.task, cell.train][cell.method]
            result = self._cell(cell, checkpoint)
            stats = cell_stats(result["records"])
            lo, hi = stats["ci95"]
            self.log(f"[cell {i + 1}/{len(cells)}] {cell.name}: {stats['successes']}/{stats['n']} = "
                     f"{100 * stats['rate']:.1f}% ({100 * lo:.1f}-{100 * hi:.1f}%)")
            results.append({**asdict(cell), **stats, "checkpoint": checkpoint, "wall_seconds": result["wall_seconds"],
                            "records": result["records"]})
        document = {
            "keto_version": __version__, "command": self.command, "config": _config_dict(self.cfg),
            "versions": versions(), "started": started,
            "finished": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "timings": self.timings, "cells": results, "comparisons": comparisons(results),
            "confusion_comparisons": comparisons(results, "confusion"),
            "pooled": {m: pooled(c for c in results if c["kind"] == "main" and c["method"] == m)
                       for m in self.cfg.methods},
            "training": {f"{t}-{s}": _training_summary(self.cfg.selfsup(t, s).out) for t, s in models},
        }
        write_json(document, self.out / "results.json")
        plot_success_rates(results, self.out / "success_rates.png")
        if self.cfg.confusion:
            plot_confusion(results, self.out / "confusion.png")
        write_report(document, self.out)
        return document

    def _timed(self, key: str, fn) -> Any:
        """Run ``fn`` and add its time under ``key``. Only work actually done is timed: a reused
        stage keeps the time it took when it was made."""
        start = time.perf_counter()
        value = fn()
        self.timings[key] = self.timings.get(key, 0.0) + time.perf_counter() - start
        tmp = self.timings_path.with_name("timings.json.tmp")
        tmp.write_text(json.dumps(self.timings, indent=2, sort_keys=True) + "\n")
        os.replace(tmp, self.timings_path)
        return value

    # -- training -------------------------------------------------------------------------------
    def _train(self, task: str, train_set: str) -> dict[str, str]:
        from keto.selfsup import run_selfsup

        ss = self.cfg.selfsup(task, train_set)
        run_dir = Path(ss.out)
        rounds = self.cfg.rounds_of(train_set)
        last = run_dir / f"model-{rounds - 1}"
        if _selfsup_done(run_dir, rounds):
            run_selfsup(ss, progress=False)  # nothing left to do, but it refuses a run with other settings
        else:
            self._timed(f"train/{task}-{train_set}/selfsup", lambda: run_selfsup(ss, progress=self.progress))
        folders = _data_folders(run_dir, rounds, ss.families)
        models = {"keto": str(last)}
        if "template" in self.cfg.methods or (self.cfg.confusion and train_set != "all"):
            library = run_dir / "templates.npz"
            if not _templates_current(library, folders):
                self._timed(f"train/{task}-{train_set}/templates", lambda: _build_templates(library, folders))
            models["template"] = str(library)
        if "end-to-end" in self.cfg.methods and train_set == "all":
            from keto.models.action_net import load_action_trials

            model, data = run_dir / "end-to-end", load_action_trials(folders)
            if not _trained_on(model, data.digest, self.cfg.end_to_end_iterations):
                self._timed(f"train/{task}-{train_set}/end-to-end",
                            lambda: _train_end_to_end(task, model, data, folders, self.cfg.end_to_end_iterations,
                                                      self.progress))
            models["end-to-end"] = str(model)
        return models

    # -- evaluation -----------------------------------------------------------------------------
    def _cell(self, cell: Cell, checkpoint: str | None) -> dict[str, Any]:
        from keto.evaluation import EvalConfig, run, summarise, write_json

        episodes = self.cfg.episodes if cell.kind == "main" else self.cfg.confusion_episodes
        config = EvalConfig(task=cell.task, policy=cell.method, tools=f"test/{cell.test}", episodes=episodes,
                            seed=self.cfg.seed, workers=self.cfg.workers, checkpoint=checkpoint)
        path = self.out / "cells" / cell.task / f"{cell.method}-train-{cell.train or 'none'}-test-{cell.test}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        previous = _load_cell(path, config)
        if previous is not None and len(previous["records"]) >= episodes:
            return summarise(config, previous["records"][:episodes], previous["wall_seconds"])
        done = [] if previous is None else previous["records"]
        wall_before = 0.0 if previous is None else previous["wall_seconds"]
        new = self._timed(f"cells/{cell.name}", lambda: run(config, progress=self.progress, start=len(done)))
        result = summarise(config, done + new["records"], wall_before + new["wall_seconds"])
        write_json(result, path)
        return result


def _config_dict(cfg: BenchmarkConfig) -> dict[str, Any]:
    d = asdict(cfg)
    d["out"] = str(cfg.out)
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


def _load_cell(path: Path, config) -> dict[str, Any] | None:
    """An earlier result of the same cell, or None. Results of other settings (another seed or
    tool set) are not reused; the worker count and the checkpoint's path do not matter."""
    if not path.exists():
        return None
    try:
        previous = json.loads(path.read_text())
        saved = previous["config"]
        records = previous["records"]
    except (ValueError, KeyError, TypeError):
        return None  # a damaged cell is run again
    same = all(saved.get(k) == getattr(config, k) for k in ("task", "policy", "tools", "seed", "layout", "explore"))
    if not same or [r.get("episode") for r in records] != list(range(len(records))):
        return None
    return previous


def _selfsup_done(run_dir: Path, rounds: int) -> bool:
    return all((run_dir / f"eval-{rounds - 1}-{f}.json").exists() for f in FAMILIES) and \
        (run_dir / f"model-{rounds - 1}" / "model.safetensors").exists()


def _data_folders(run_dir: Path, rounds: int, families: tuple[str, ...]) -> list[Path]:
    return [run_dir / "data" / f"round-{r}-{f}" for r in range(rounds) for f in families]


def _templates_current(path: Path, folders: list[Path]) -> bool:
    """Whether the library at ``path`` was built from exactly these dataset folders (a run that
    has grown since needs a new one; an unreadable file is rebuilt)."""
    from keto.policies.template import TemplateLibrary

    if not path.exists():
        return False
    try:
        sources = TemplateLibrary.load(path).meta.get("sources", [])
    except KetoError:
        return False
    return sorted(Path(s).name for s in sources) == sorted(f.name for f in folders)


def _build_templates(path: Path, folders: list[Path]) -> None:
    from keto.policies.template import TemplateLibrary

    TemplateLibrary.from_datasets(folders).save(path)


def _trained_on(model: Path, data_hash: str, iterations: int) -> bool:
    """Whether the model folder holds a model trained on these trials for long enough."""
    config = model / "config.json"
    if not config.exists():
        return False
    saved = json.loads(config.read_text())
    return saved.get("data_hash") == data_hash and saved.get("iterations_done", 0) >= iterations


def _train_end_to_end(task: str, out: Path, data, folders: list[Path], iterations: int, progress: bool) -> None:
    """End-to-End on the run's trials, for as many iterations as KETO's last round."""
    from keto.models.action_net import ActionTrainer
    from keto.training import TrainConfig

    ActionTrainer(TrainConfig(task=task, iterations=iterations), data, out,
                  meta={"data": [str(f) for f in folders], "trials": len(data)}).run(progress=progress)


def _training_summary(run_dir: Path) -> dict[str, Any]:
    curve = run_dir / "curve.json"
    saved = run_dir / "selfsup.json"
    return {"folder": str(run_dir), "curve": json.loads(curve.read_text())["rounds"] if curve.exists() else None,
            "settings": json.loads(saved.read_text()) if saved.exists() else None}


def versions() -> dict[str, str]:
    """The versions that decide the numbers."""
    out = {"keto": __version__, "python": platform.python_version(), "platform": platform.platform(),
           "cpus": str(os.cpu_count())}
    for package in ("numpy", "scipy", "torch", "pybullet", "gymnasium", "clarabel", "trimesh"):
        try:
            out[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            out[package] = "not installed"
    return out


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
    for ax, task in zip(axes[0], tasks):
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
            ax.bar(xs, ys, width * 0.92, yerr=errs, capsize=2, color=COLOURS.get(method, None),
                   label=LABELS.get(method, method), error_kw={"elinewidth": 0.8})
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
    """Rows: KETO, Template; columns: tasks; each panel train family x test family."""
    plt = _pyplot()
    conf = [c for c in cells if c["kind"] == "confusion"]
    tasks = list(dict.fromkeys(c["task"] for c in conf))
    methods = [m for m in CONFUSION_METHODS if any(c["method"] == m for c in conf)]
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
            ax.set_title(f"{LABELS[method]}: {task}", fontsize=9)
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


def build_report(doc_data: dict[str, Any]) -> _Doc:
    """The report of a results document (see :meth:`Benchmark.run`)."""
    cfg = doc_data["config"]
    cells = doc_data["cells"]
    main = [c for c in cells if c["kind"] == "main"]
    methods = list(dict.fromkeys(c["method"] for c in main))
    by = {(c["task"], c["test"], c["method"]): c for c in main}
    rows_keys = list(dict.fromkeys((c["task"], c["test"]) for c in main))
    timings = doc_data.get("timings", {})
    train_s = sum(v for k, v in timings.items() if k.startswith("train/"))
    cell_s = sum(v for k, v in timings.items() if k.startswith("cells/"))

    d = _Doc()
    d.heading("keto benchmark", 1)
    d.para(f"Task success on held-out test tools, {cfg['episodes']} episodes per cell (seeds {cfg['seed']} to "
           f"{cfg['seed'] + cfg['episodes'] - 1}, the same for every method). Rates are unconditional: every "
           f"episode counts and a dropped tool is a failure. Brackets: Wilson 95 % intervals; **bold**: the best "
           f"method of a row.")
    if doc_data.get("command"):
        d.code(doc_data["command"])
    d.para(f"Wall time spent in this folder: training {_minutes(train_s)}, evaluation {_minutes(cell_s)} "
           f"(stages reused from an earlier run keep the time they took then). Finished {doc_data['finished']}.")

    d.heading("Task success")
    header = ["task", "tools"] + [LABELS.get(m, m) for m in methods]
    rows = []
    for task, test in rows_keys:
        row_cells = {m: by[task, test, m] for m in methods if (task, test, m) in by}
        best = max((c["rate"] for m, c in row_cells.items() if m != "oracle"), default=None)
        row = [task, f"test/{test}"]
        for m in methods:
            c = row_cells.get(m)
            text = "-" if c is None else _with_ci(c)
            row.append(f"**{text}**" if c is not None and m != "oracle" and c["rate"] == best else text)
        rows.append(row)
    pooled_row = ["all", "pooled"] + [_with_ci(doc_data["pooled"][m]) if doc_data["pooled"][m]["n"] else "-"
                                      for m in methods]
    d.table(header, rows + [pooled_row])
    d.image("success_rates.png", "task success per method, task and tool family")

    if doc_data["comparisons"]:
        d.heading("KETO against each baseline")
        d.para(f"Every method met the same episodes, so the test is paired: an exact McNemar test on the "
               f"episodes where exactly one of the two succeeded. better / worse: p < {ALPHA}; tie: not "
               f"significant. The last column says whether the two Wilson intervals are also disjoint (a "
               f"stricter, unpaired criterion).")
        counts: dict[str, int] = {}
        for c in doc_data["comparisons"]:
            counts[c["verdict"]] = counts.get(c["verdict"], 0) + 1
        d.table(["task", "tools", "baseline", "KETO", "baseline rate", "difference", "only KETO / only baseline",
                 "p (McNemar)", "verdict", "intervals"],
                [[c["task"], f"test/{c['test']}", LABELS.get(c["baseline"], c["baseline"]), _pct(c["keto"]),
                  _pct(c["baseline_rate"]), f"{100 * c['difference']:+.1f} points",
                  f"{c['keto_only']} / {c['baseline_only']}", f"{c['p_value']:.2g}", c["verdict"],
                  "disjoint" if c["intervals"] != "overlap" else "overlap"]
                 for c in doc_data["comparisons"]])
        d.para("In total: " + ", ".join(f"{v} {k}" for k, v in sorted(counts.items())) + ".")

    conf = [c for c in cells if c["kind"] == "confusion"]
    if conf:
        d.heading("Cross-category generalisation")
        rounds = cfg.get("confusion_rounds") or cfg["rounds"]
        d.para(f"KETO and Template trained on one family of training tools only ({rounds} self-supervised rounds of "
               f"{cfg['episodes_per_round']} trials, all on that family), tested on both test families "
               f"({cfg['confusion_episodes']} episodes per cell). The diagonal is in-category; off the diagonal the "
               f"test tools belong to a family the method never saw.")
        cby = {(c["task"], c["method"], c["train"], c["test"]): c for c in conf}
        ctests = list(dict.fromkeys(c["test"] for c in conf))
        rows = []
        for task in dict.fromkeys(c["task"] for c in conf):
            for method in CONFUSION_METHODS:
                for train in ("hammer", "other"):
                    if not any((task, method, train, t) in cby for t in ctests):
                        continue
                    rows.append([task, LABELS[method], f"train/{train}"] +
                                [_with_ci(cby[task, method, train, t]) if (task, method, train, t) in cby else "-"
                                 for t in ctests])
        d.table(["task", "method", "trained on"] + [f"test/{t}" for t in ctests], rows)
        d.image("confusion.png", "train family x test family success for KETO and Template")
        pairs = doc_data.get("confusion_comparisons", [])
        if pairs:
            d.para("KETO against Template with the same training tools, on the same episodes (exact McNemar test):")
            d.table(["task", "trained on", "tested on", "KETO", "Template", "difference", "only KETO / only Template",
                     "p (McNemar)", "verdict"],
                    [[c["task"], f"train/{c['train']}", f"test/{c['test']}", _pct(c["keto"]), _pct(c["baseline_rate"]),
                      f"{100 * c['difference']:+.1f} points", f"{c['keto_only']} / {c['baseline_only']}",
                      f"{c['p_value']:.2g}", c["verdict"]] for c in pairs])

    d.heading("Grasps and the authors' accounting")
    d.para("Grasp rate: the tool was lifted; success given a held grasp: successes over grasped episodes. "
           "Conditional: the authors' code left out episodes that never tested the keypoints (here "
           + ", ".join(CONDITIONAL_EXCLUDED) + "); shown for comparison only.")
    d.table(["task", "tools", "method", "trained on", "unconditional", "grasp rate", "success given grasp",
             "conditional"],
            [[c["task"], f"test/{c['test']}", LABELS.get(c["method"], c["method"]), c["train"] or "-",
              f"{c['successes']}/{c['n']} = {_pct(c['rate'])}", _pct(c["grasp_rate"]), _pct(c["success_given_grasp"]),
              f"{c['conditional']['successes']}/{c['conditional']['n']} = {_pct(c['conditional']['rate'])}"]
             for c in cells])

    d.heading("Failure reasons")
    d.table(["task", "tools", "method", "trained on", "failures"],
            [[c["task"], f"test/{c['test']}", LABELS.get(c["method"], c["method"]), c["train"] or "-",
              ", ".join(f"{k} {v}" for k, v in c["failures"].items()) or "-"] for c in cells])

    d.heading("Training")
    d.para(f"Every learned method of a task learns from the same `keto selfsup` run: {cfg['rounds']} rounds of "
           f"{cfg['episodes_per_round']} trials (round 0 with the heuristic), {cfg['iterations']} iterations in "
           f"round 1 and half as many more in each later round; Template uses that run's successful trials, "
           f"End-to-End trains for as many iterations as KETO's last round on all its trials. The single-family "
           f"runs of the cross-category experiment (TASK-hammer, TASK-other) have "
           f"{cfg.get('confusion_rounds') or cfg['rounds']} rounds, all trials on that family.")
    trows = []
    for name, t in doc_data["training"].items():
        last = (t["curve"] or [{}])[-1]
        rates = ", ".join(f"test/{f} {_pct(last[f]['success_rate'])}" for f in FAMILIES if f in last)
        trows.append([name, str(last.get("trials", "-")), rates or "-",
                      _minutes(timings.get(f"train/{name}/selfsup", 0.0)) if f"train/{name}/selfsup" in timings
                      else "reused"])
    d.table(["run", "trials", "last round's own evaluation (seeds 900000+)", "wall time here"], trows)

    d.heading("Protocol")
    d.bullets([
        "Tools: built-in sets train/hammer and train/other (300 each) for learning, test/hammer and test/other "
        "(300 each, disjoint random streams) for every reported rate.",
        "Episode i of a cell: env seed SEED + i, tool i mod 300; the world is rebuilt at every reset, so a cell is a "
        "deterministic function of its settings.",
        "Success: the task's goal is reached, no robot contact with the fixtures, and the tool is still held after "
        "a final lift. See docs/PROTOCOL.md for the tasks' thresholds and how these numbers relate to the paper's.",
    ])
    d.heading("Versions")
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
