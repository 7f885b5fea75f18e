"""The self-supervised loop (Sec. IV-C): trials label keypoints, the generator learns from them.

Round 0 collects trials with the heuristic (the paper's bootstrap). Every later round collects
with the current model, trying a lower-ranked candidate now and then (``explore``), retrains on
all trials so far (warm-started from the previous round's weights) and evaluates the new model on
the held-out test tools on both test families. Trials are collected on ``train/hammer`` and
``train/other`` alike, or on one of them only (``families``): the cross-category experiment trains
on hammers only or non-hammers only and tests on both.

The run folder::

    RUN/data/round-R-FAMILY/   one crash-safe dataset per round and tool family (keto.data)
    RUN/model-R/               the checkpoint after round R (config.json + model.safetensors)
    RUN/eval-R-FAMILY.json     the evaluation of model R on test/FAMILY
    RUN/curve.json, curve.png  success per round on each test family
    RUN/selfsup.json           the configuration, so a rerun resumes instead of starting over

Every step is skipped when its output is complete, so a stopped loop resumes where it was.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from keto.errors import KetoError
from keto.training import TrainConfig, Trainer, TrialData

FAMILIES = ("hammer", "other")
ROUND_SEED = 100_000  # seeds of round r start at seed + r * ROUND_SEED: no trial is repeated


@dataclass(frozen=True)
class SelfSupConfig:
    """The loop's settings.

    Args:
        task: task name.
        out: run folder.
        rounds: collection rounds including the heuristic round 0.
        episodes_per_round: trials per round (split evenly over the train families).
        eval_episodes: test episodes per family after each round.
        workers: worker processes for collection and evaluation.
        explore: probability that the model tries a lower-ranked candidate while collecting.
        iterations: training iterations in round 1; later rounds add ``iterations // 2``.
        seed: base seed.
        families: the train families trials are collected on (evaluation is always on both test
            families).
    """

    task: str
    out: Path
    rounds: int = 4
    episodes_per_round: int = 400
    eval_episodes: int = 100
    workers: int = 2
    explore: float = 0.2
    iterations: int = 3000
    seed: int = 0
    train: TrainConfig = field(default_factory=TrainConfig)
    families: tuple[str, ...] = FAMILIES

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["out"] = str(self.out)
        d["train"] = self.train.to_dict()
        d["families"] = list(self.families)
        return d

    def identity(self) -> dict[str, Any]:
        """The settings that decide the trials and models: a run folder with other settings is
        another run. Moving the folder, the worker count and a longer schedule are not."""
        return _identity(self.to_dict())


def _identity(saved: dict[str, Any]) -> dict[str, Any]:
    ident = {k: v for k, v in saved.items() if k not in ("rounds", "workers", "out")}
    ident.setdefault("families", list(FAMILIES))  # runs written before ``families`` existed used both
    return ident


def load_trials(folders: list[Path]) -> TrialData:
    """All labelled trials of the given dataset folders, as training data."""
    from keto.data import open_dataset

    points, keypoints, success, failure = [], [], [], []
    for folder in folders:
        arrays = open_dataset(folder).arrays()
        if len(arrays["seed"]) == 0:
            continue
        points.append(arrays["points"])
        keypoints.append(arrays["keypoints"])
        success.append(arrays["success"])
        failure.append(arrays["failure"])
    if not points:
        raise KetoError(f"no trials in {', '.join(map(str, folders))}")
    return TrialData.from_arrays(np.concatenate(points), np.concatenate(keypoints), np.concatenate(success),
                                 np.concatenate(failure))


def _complete(folder: Path, episodes: int) -> bool:
    if not folder.exists():
        return False
    from keto.data import open_dataset

    try:
        return len(open_dataset(folder)) >= episodes
    except KetoError:
        return False


def run_selfsup(cfg: SelfSupConfig, progress: bool = True) -> dict[str, Any]:
    """Run (or resume) the loop; returns the learning curve."""
    from keto.data import CollectConfig, collect_dataset
    from keto.evaluation import EvalConfig, run, write_json

    if cfg.rounds < 1 or cfg.episodes_per_round < 2 or cfg.eval_episodes < 1:
        raise KetoError("selfsup needs rounds >= 1, episodes-per-round >= 2 and eval-episodes >= 1")
    unknown = [f for f in cfg.families if f not in FAMILIES]
    if not cfg.families or unknown or len(set(cfg.families)) != len(cfg.families):
        raise KetoError(f"selfsup families must be distinct names among {', '.join(FAMILIES)}, "
                        f"got {', '.join(cfg.families) or 'none'}")
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    saved = out / "selfsup.json"
    if saved.exists() and _identity(json.loads(saved.read_text())) != cfg.identity():
        raise KetoError(f"{out} holds a self-supervised run with other settings; use another --out")
    saved.write_text(json.dumps(cfg.to_dict(), indent=2) + "\n")
    per_family = cfg.episodes_per_round // len(cfg.families)
    curve: list[dict[str, Any]] = []
    data_folders: list[Path] = []
    for r in range(cfg.rounds):
        checkpoint = None if r == 0 else out / f"model-{r - 1}"
        for family in cfg.families:
            # a family keeps its seeds whichever other families are trained alongside it
            k = FAMILIES.index(family)
            folder = out / "data" / f"round-{r}-{family}"
            data_folders.append(folder)
            if _complete(folder, per_family):
                continue
            collect_dataset(CollectConfig(
                out=folder, task=cfg.task, policy="heuristic" if r == 0 else "keto", tools=f"train/{family}",
                episodes=per_family, seed=cfg.seed + r * ROUND_SEED + k * (ROUND_SEED // 2), workers=cfg.workers,
                checkpoint=None if checkpoint is None else str(checkpoint), explore=0.0 if r == 0 else cfg.explore),
                progress=progress)
            if not _complete(folder, per_family):
                # training on a partial round would silently change the run; a rerun resumes the collection
                raise KetoError(f"collecting {folder} did not finish (a worker died?); rerun the same command to resume")
        model_dir = out / f"model-{r}"
        iterations = cfg.iterations + r * (cfg.iterations // 2)
        if not _trained(model_dir, iterations):
            data = load_trials(data_folders)
            train_cfg = TrainConfig(**{**asdict(cfg.train), "task": cfg.task, "iterations": iterations,
                                       "network": cfg.train.network})
            trainer = Trainer(train_cfg, data, model_dir, meta={"round": r, "trials": len(data)})
            resume = (model_dir / "train_state.json").exists() and _same_data(model_dir, data)
            if not resume and checkpoint is not None:
                trainer.warm_start(checkpoint)
            trainer.run(progress=progress, resume=resume)
        point: dict[str, Any] = {"round": r, "trials": sum(len(_open(f)) for f in data_folders)}
        for family in FAMILIES:
            path = out / f"eval-{r}-{family}.json"
            if not path.exists():
                result = run(EvalConfig(task=cfg.task, policy="keto", tools=f"test/{family}",
                                        episodes=cfg.eval_episodes, seed=cfg.seed + 900_000, workers=cfg.workers,
                                        checkpoint=str(model_dir)), progress=progress)
                write_json(result, path)
            result = json.loads(path.read_text())
            point[family] = {"success_rate": result["success_rate"], "ci95": result["ci95"],
                             "episodes": result["episodes"]}
        curve.append(point)
        _write_curve(out, cfg.task, curve)
    return {"task": cfg.task, "rounds": curve}


def _open(folder: Path):
    from keto.data import open_dataset

    return open_dataset(folder)


def _trained(model_dir: Path, iterations: int) -> bool:
    config = model_dir / "config.json"
    if not config.exists():
        return False
    return json.loads(config.read_text()).get("iterations_done", 0) >= iterations


def _same_data(model_dir: Path, data: TrialData) -> bool:
    state = json.loads((model_dir / "train_state.json").read_text())
    return state.get("data_hash") == data.digest


def _write_curve(out: Path, task: str, curve: list[dict[str, Any]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    (out / "curve.json").write_text(json.dumps({"task": task, "rounds": curve}, indent=2) + "\n")
    fig, ax = plt.subplots(figsize=(5, 3.5), dpi=110)
    rounds = [p["round"] for p in curve]
    for family, colour in zip(FAMILIES, ("tab:blue", "tab:orange")):
        rate = np.array([p[family]["success_rate"] for p in curve])
        lo = np.array([p[family]["ci95"][0] for p in curve])
        hi = np.array([p[family]["ci95"][1] for p in curve])
        ax.plot(rounds, rate, "o-", color=colour, label=f"test/{family}")
        ax.fill_between(rounds, lo, hi, color=colour, alpha=0.15)
    ax.set_xlabel("round (0 = trained on heuristic trials only)")
    ax.set_ylabel("task success")
    ax.set_ylim(0, 1)
    ax.set_xticks(rounds)
    ax.set_title(f"keto self-supervised learning: {task}")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "curve.png")
    plt.close(fig)
