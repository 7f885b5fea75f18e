"""The self-supervised loop (Sec. IV-C), for any method that learns from trials.

Round 0 collects trials with the heuristic (the paper's bootstrap); these trials are the same for
every method (same seeds), and a benchmark collects them once for all methods (``bootstrap``).
Every later round collects with the method's own current checkpoint, trying a lower-ranked
candidate now and then (``explore``), and refits the method on all of its own trials so far
(:meth:`keto.methods.Method.fit`, warm-started from the previous round) with the same budget for
every method: ``iterations`` in round 0 and ``iterations // 2`` more in each later round. After
every round the checkpoint is evaluated on the validation tools (``val/hammer``, ``val/other``),
never on the test tools, so the curves can guide choices without touching the reported numbers.
Trials are collected on ``train/hammer`` and ``train/other`` alike, or on one of them only
(``families``): the cross-category experiment trains on one family and tests on both.

The run folder::

    RUN/data/round-R-FAMILY/   one crash-safe dataset per round and tool family (keto.data);
                               round 0 lives in BOOTSTRAP/data/ when a bootstrap folder is given
    RUN/model-R/               the method's checkpoint after round R
    RUN/val-R-FAMILY.json      the evaluation of checkpoint R on val/FAMILY
    RUN/curve.json, curve.png  success per round on each validation family
    RUN/timings.json           seconds of every step this folder's runs actually did
    RUN/selfsup.json           the configuration, so a rerun resumes instead of starting over

Every step is skipped when its output is complete, so a stopped loop resumes where it was.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from keto.errors import KetoError
from keto.provenance import StageTimes

FAMILIES = ("hammer", "other")
ROUND_SEED = 100_000  # seeds of round r start at seed + r * ROUND_SEED: no trial is repeated
VAL_SEED = 900_000  # validation episodes of every round start here
BOOTSTRAP_POLICY = "heuristic"


@dataclass(frozen=True)
class SelfSupConfig:
    """The loop's settings.

    Args:
        task: task name.
        out: run folder.
        method: the learning method (a registry name; it must train).
        rounds: collection rounds including the heuristic round 0.
        episodes_per_round: trials per round (split evenly over the train families).
        eval_episodes: validation episodes per family after each round.
        workers: worker processes for collection and evaluation.
        explore: probability that the method tries a lower-ranked candidate while collecting.
        iterations: fitting iterations in round 0; every later round adds ``iterations // 2``.
        seed: base seed of the trials and of every fit.
        families: the train families trials are collected on (validation is always on both).
        bootstrap: folder whose ``data/round-0-FAMILY`` datasets are round 0 (shared by the
            methods of a benchmark); None keeps round 0 in this run's folder.
    """

    task: str
    out: Path
    method: str = "keto"
    rounds: int = 4
    episodes_per_round: int = 400
    eval_episodes: int = 100
    workers: int = 2
    explore: float = 0.2
    iterations: int = 3000
    seed: int = 0
    families: tuple[str, ...] = FAMILIES
    bootstrap: Path | None = None

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["out"] = str(self.out)
        d["bootstrap"] = None if self.bootstrap is None else str(self.bootstrap)
        d["families"] = list(self.families)
        return d

    def identity(self) -> dict[str, Any]:
        """The settings that decide the trials and models: a run folder with other settings is
        another run. Moving the folders, the worker count and a longer schedule are not."""
        return _identity(self.to_dict())

    @property
    def per_family(self) -> int:
        """Trials per round and train family."""
        return self.episodes_per_round // len(self.families)

    def iterations_of(self, r: int) -> int:
        """The fitting budget of round ``r`` (the same for every method)."""
        return self.iterations + r * (self.iterations // 2)

    def folder(self, r: int, family: str) -> Path:
        """The dataset of round ``r`` on ``train/family``."""
        root = Path(self.bootstrap) if r == 0 and self.bootstrap is not None else Path(self.out)
        return root / "data" / f"round-{r}-{family}"

    def folders(self, upto: int) -> list[Path]:
        """Every dataset of rounds ``0 .. upto``: what round ``upto`` fits on."""
        return [self.folder(r, f) for r in range(upto + 1) for f in self.families]

    def model_dir(self, r: int) -> Path:
        return Path(self.out) / f"model-{r}"

    def round_seed(self, r: int, family: str) -> int:
        # a family keeps its seeds whichever other families are trained alongside it
        return self.seed + r * ROUND_SEED + FAMILIES.index(family) * (ROUND_SEED // 2)


def _identity(saved: dict[str, Any]) -> dict[str, Any]:
    ident = {k: v for k, v in saved.items() if k not in ("rounds", "workers", "out", "bootstrap", "train")}
    ident.setdefault("families", list(FAMILIES))  # runs written before ``families`` existed used both
    ident.setdefault("method", "keto")  # and before methods other than KETO had loops
    return ident


def complete(folder: Path, episodes: int) -> bool:
    """Whether the dataset ``folder`` holds at least ``episodes`` episodes."""
    if not Path(folder).exists():
        return False
    from keto.data import open_dataset

    try:
        return len(open_dataset(folder)) >= episodes
    except KetoError:
        return False


def validate(cfg: SelfSupConfig):
    """The method of ``cfg``, or a one-line KetoError for settings the loop cannot run."""
    from keto.methods import get_method

    if cfg.rounds < 1 or cfg.episodes_per_round < 2 or cfg.eval_episodes < 1:
        raise KetoError("selfsup needs rounds >= 1, episodes-per-round >= 2 and eval-episodes >= 1")
    if cfg.iterations < 1:
        raise KetoError(f"--iterations must be at least 1, got {cfg.iterations}")
    if not 0.0 <= cfg.explore <= 1.0:
        raise KetoError(f"--explore must be within [0, 1], got {cfg.explore}")
    unknown = [f for f in cfg.families if f not in FAMILIES]
    if not cfg.families or unknown or len(set(cfg.families)) != len(cfg.families):
        raise KetoError(f"selfsup families must be distinct names among {', '.join(FAMILIES)}, "
                        f"got {', '.join(cfg.families) or 'none'}")
    if cfg.episodes_per_round < len(cfg.families):
        raise KetoError(f"--episodes-per-round must be at least {len(cfg.families)} (one per train family)")
    method = get_method(cfg.method)
    if not method.trains:
        raise KetoError(f"method {cfg.method!r} does not learn from trials; selfsup needs one that does")
    return method


def collect_round(cfg: SelfSupConfig, r: int, checkpoint: str | None, progress: bool = True,
                  timer: Any = None) -> None:
    """Collect round ``r`` on every train family where it is not complete yet (round 0: the
    heuristic; later rounds: ``cfg.method`` with ``checkpoint``)."""
    from keto.data.collect import CollectConfig
    from keto.data.collect import collect as collect_dataset

    for family in cfg.families:
        folder = cfg.folder(r, family)
        if complete(folder, cfg.per_family):
            continue
        config = CollectConfig(
            out=folder, task=cfg.task, policy=BOOTSTRAP_POLICY if r == 0 else cfg.method, tools=f"train/{family}",
            episodes=cfg.per_family, seed=cfg.round_seed(r, family), workers=cfg.workers,
            checkpoint=None if r == 0 else checkpoint, explore=0.0 if r == 0 else cfg.explore)
        work = lambda config=config: collect_dataset(config, progress=progress)  # noqa: E731
        timer(f"collect-{r}-{family}", work) if timer is not None else work()
        if not complete(folder, cfg.per_family):
            # fitting on a partial round would silently change the run; a rerun resumes the collection
            raise KetoError(f"collecting {folder} did not finish (a worker died?); rerun the same command to resume")


def run_selfsup(cfg: SelfSupConfig, progress: bool = True) -> dict[str, Any]:
    """Run (or resume) the loop; returns the learning curve."""
    from keto.methods import Budget

    method = validate(cfg)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    saved = out / "selfsup.json"
    if saved.exists() and _identity(json.loads(saved.read_text())) != cfg.identity():
        raise KetoError(f"{out} holds a self-supervised run with other settings; use another --out")
    saved.write_text(json.dumps(cfg.to_dict(), indent=2) + "\n")
    timer = StageTimes(out / "timings.json")
    curve: list[dict[str, Any]] = []
    checkpoint: str | None = None
    for r in range(cfg.rounds):
        collect_round(cfg, r, checkpoint, progress, timer)
        folders = cfg.folders(r)
        model_dir = cfg.model_dir(r)
        budget = Budget(iterations=cfg.iterations_of(r), seed=cfg.seed, warm_start=checkpoint)
        if not method.is_current(cfg.task, folders, model_dir, budget):
            timer(f"fit-{r}", lambda folders=folders, model_dir=model_dir, budget=budget:
                  method.fit(cfg.task, folders, model_dir, budget, progress=progress))
        checkpoint = str(method.checkpoint_of(model_dir))
        point: dict[str, Any] = {"round": r, "trials": sum(_count(f) for f in folders), "iterations": budget.iterations}
        for family in FAMILIES:
            point[family] = _validation(cfg, r, family, checkpoint, progress, timer)
        curve.append(point)
        _write_curve(out, cfg, method, curve)
    return {"task": cfg.task, "method": cfg.method, "tools": "val", "rounds": curve}


def _validation(cfg: SelfSupConfig, r: int, family: str, checkpoint: str, progress: bool, timer: StageTimes) -> dict:
    """Checkpoint ``r`` on val/``family``, reused only when it evaluated this very checkpoint."""
    from keto.evaluation import EvalConfig, run, write_json
    from keto.provenance import digest_path

    path = Path(cfg.out) / f"val-{r}-{family}.json"
    config = EvalConfig(task=cfg.task, policy=cfg.method, tools=f"val/{family}", episodes=cfg.eval_episodes,
                        seed=cfg.seed + VAL_SEED, workers=cfg.workers, checkpoint=checkpoint)
    digest = digest_path(checkpoint)
    result = None
    if path.exists():
        try:
            result = json.loads(path.read_text())
        except ValueError:
            result = None
        if result is not None and (result.get("checkpoint_digest") != digest or result.get("episodes") !=
                                   cfg.eval_episodes or result.get("tools") != config.tools):
            result = None
    if result is None:
        result = timer(f"val-{r}-{family}", lambda: run(config, progress=progress))
        result["checkpoint_digest"] = digest
        write_json(result, path)
    return {"success_rate": result["success_rate"], "ci95": result["ci95"], "episodes": result["episodes"]}


def _count(folder: Path) -> int:
    from keto.data import open_dataset

    return len(open_dataset(folder))


def _write_curve(out: Path, cfg: SelfSupConfig, method: Any, curve: list[dict[str, Any]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    doc = {"task": cfg.task, "method": cfg.method, "tools": "val", "rounds": curve}
    (out / "curve.json").write_text(json.dumps(doc, indent=2) + "\n")
    fig, ax = plt.subplots(figsize=(5, 3.5), dpi=110)
    rounds = [p["round"] for p in curve]
    for family, colour in zip(FAMILIES, ("tab:blue", "tab:orange"), strict=True):
        rate = np.array([p[family]["success_rate"] for p in curve])
        lo = np.array([p[family]["ci95"][0] for p in curve])
        hi = np.array([p[family]["ci95"][1] for p in curve])
        ax.plot(rounds, rate, "o-", color=colour, label=f"val/{family}")
        ax.fill_between(rounds, lo, hi, color=colour, alpha=0.15)
    ax.set_xlabel("round (0 = fitted to heuristic trials only)")
    ax.set_ylabel("task success (validation tools)")
    ax.set_ylim(0, 1)
    ax.set_xticks(rounds)
    ax.set_title(f"{method.label or cfg.method} self-supervised learning: {cfg.task}")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "curve.png")
    plt.close(fig)
