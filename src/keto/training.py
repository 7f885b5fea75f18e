"""Training the keypoint generator from trials (Sec. IV-C), with validation, logs and resume.

The proposal CVAE learns from successful trials only (l1 reconstruction + weighted KL). The
evaluator learns from all trials with balanced batches: half successes, half failures, and part
of the failures replaced by *perturbed successes* (grasp or function point moved by several
centimetres, or the effect direction turned) so that it also learns where keypoints must not be,
which the real failures alone cover thinly.

Every example is seen in the canonical tool frame with a small random turn and a random subset of
its points, so the networks do not overfit the frame's exact orientation or the point sampling.

A run folder holds ``model.safetensors`` + ``config.json`` (the checkpoint, see
:mod:`keto.models.generator`), ``train_state.safetensors`` + ``train_state.json`` (optimiser
moments and random states, for ``--resume``), ``metrics.csv`` and TensorBoard event files.
Nothing on any load path is a pickle.
"""

from __future__ import annotations

import csv
import hashlib
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from keto.errors import KetoError
from keto.models.frame import CanonicalFrame
from keto.models.generator import KeypointGenerator, triples_to_canonical
from keto.models.networks import NetConfig

#: failures that say nothing about the keypoints
UNLABELLED_FAILURES = ("error", "spawn_failed", "invalid_action", "no_action")


@dataclass(frozen=True)
class TrainConfig:
    """Training hyper-parameters; ``paper()`` gives the paper's schedule (far too slow for a CPU)."""

    task: str = "hammer"
    iterations: int = 3000
    batch: int = 32
    lr: float = 1e-3
    kl_weight: float = 0.01
    perturb_fraction: float = 0.4
    augment_degrees: float = 10.0
    val_fraction: float = 0.1
    eval_every: int = 250
    seed: int = 0
    threads: int = 2
    network: NetConfig = field(default_factory=NetConfig)

    @staticmethod
    def paper(task: str) -> TrainConfig:
        return TrainConfig(task=task, iterations=120_000, batch=128, lr=1e-4, network=NetConfig.paper())

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["network"] = self.network.to_dict()
        return d


@dataclass
class TrialData:
    """Trials in the canonical frame: clouds (N, P, 3), triples (N, 8), labels (N,)."""

    points: np.ndarray
    triples: np.ndarray
    success: np.ndarray
    digest: str

    @staticmethod
    def from_arrays(points: np.ndarray, keypoints: np.ndarray, success: np.ndarray,
                    failure: np.ndarray | None = None) -> TrialData:
        points = np.asarray(points, dtype=np.float64)
        keypoints = np.asarray(keypoints, dtype=np.float64)
        success = np.asarray(success, dtype=bool)
        if points.ndim != 3 or points.shape[2] != 3 or keypoints.shape[1:] != (3, 3) or len(points) != len(keypoints):
            raise KetoError(f"training data has the wrong shapes: points {points.shape}, keypoints {keypoints.shape}")
        keep = np.all(np.isfinite(keypoints.reshape(len(keypoints), -1)), axis=1)
        if failure is not None:
            keep &= ~np.isin(np.asarray(failure).astype(str), UNLABELLED_FAILURES)
        points, keypoints, success = points[keep], keypoints[keep], success[keep]
        digest = hashlib.sha256(points.tobytes() + keypoints.tobytes() + success.tobytes()).hexdigest()[:16]
        canon = np.empty_like(points, dtype=np.float32)
        triples = np.empty((len(points), 8), dtype=np.float32)
        for i in range(len(points)):
            frame = CanonicalFrame.of(points[i])
            canon[i] = frame.to_canonical(points[i])
            triples[i] = triples_to_canonical(frame, keypoints[i])
        return TrialData(canon, triples, success, digest)

    @property
    def targets(self) -> np.ndarray:
        """What the networks learn to produce and score: the canonical triples."""
        return self.triples

    def __len__(self) -> int:
        return len(self.success)


def load_trials(folders: list[Path]) -> TrialData:
    """All labelled trials of the given ``keto collect`` dataset folders, as training data."""
    from keto.data.store import stack_arrays

    fields = ("points", "keypoints", "success", "failure")
    arrays, _ = stack_arrays(folders, fields)
    return TrialData.from_arrays(*(arrays[k] for k in fields))


def _rotate(points: torch.Tensor, triples: torch.Tensor, angle: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    c, s = torch.cos(angle)[:, None], torch.sin(angle)[:, None]

    def turn(xy: torch.Tensor) -> torch.Tensor:
        x, y = xy[..., 0], xy[..., 1]
        cc, ss = (c, s) if xy.dim() == 3 else (c[:, 0], s[:, 0])
        return torch.stack([cc * x - ss * y, ss * x + cc * y], dim=-1)

    points = torch.cat([turn(points[..., :2]), points[..., 2:]], dim=-1)
    triples = torch.cat([turn(triples[:, 0:2]), triples[:, 2:3], turn(triples[:, 3:5]), triples[:, 5:6],
                         turn(triples[:, 6:8])], dim=-1)
    return points, triples


def roc_auc(labels: np.ndarray, scores: np.ndarray) -> float:
    """Area under the ROC curve by the rank statistic (ties get half credit)."""
    labels = np.asarray(labels, dtype=bool)
    pos, neg = scores[labels], scores[~labels]
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    order = np.argsort(np.concatenate([pos, neg]), kind="stable")
    ranks = np.empty(len(order))
    values = np.concatenate([pos, neg])[order]
    i = 0
    while i < len(values):  # average ranks over ties
        j = i
        while j + 1 < len(values) and values[j + 1] == values[i]:
            j += 1
        ranks[order[i:j + 1]] = (i + j) / 2 + 1
        i = j + 1
    return float((ranks[: len(pos)].sum() - len(pos) * (len(pos) + 1) / 2) / (len(pos) * len(neg)))


class Trainer:
    """Trains one CVAE + evaluator pair; ``run`` can stop and resume at any checkpoint.

    This class trains the :class:`KeypointGenerator` on :class:`TrialData`. Another pair (the
    End-to-End baseline's :class:`keto.models.action_net.ActionTrainer`) reuses the recipe by
    naming its model class, the slots of its target vector that :meth:`_perturb` moves, and
    how a small turn of the canonical frame acts on its targets (:meth:`_turn`).
    """

    #: the model pair trained (a :class:`keto.models.checkpoint.ModelPair`)
    MODEL: type = KeypointGenerator
    #: hold out ``val_fraction`` of the trials for validation
    VALIDATES = True
    #: target slots a perturbed success moves by 3-8 cm: grasp point xy, function point xy
    SHIFT_SLOTS: tuple[tuple[int, int], ...] = ((0, 2), (3, 5))
    #: the target slots of a planar direction a perturbed success turns: the effect direction
    TURN_SLOT: tuple[int, int] = (6, 8)

    def __init__(self, config: TrainConfig, data: TrialData, out: Path | None = None,
                 meta: dict[str, Any] | None = None) -> None:
        if data.success.sum() < 1:
            raise KetoError("need at least one successful trial to train (the CVAE learns from successes)")
        self.config, self.data, self.out = config, data, None if out is None else Path(out)
        torch.manual_seed(config.seed)
        self.model = self.MODEL(config.task, config.network,
                                {"training": config.to_dict(), "data_hash": data.digest, **(meta or {})})
        self.opt_cvae = torch.optim.Adam(self.model.cvae.parameters(), lr=config.lr)
        self.opt_eval = torch.optim.Adam(self.model.evaluator.parameters(), lr=config.lr)
        self.rng = np.random.default_rng(config.seed)
        self.torch_gen = torch.Generator().manual_seed(config.seed)
        if self.VALIDATES:
            order = self.rng.permutation(len(data))
            n_val = max(1, int(round(config.val_fraction * len(data)))) if len(data) >= 10 else 0
            self.val, self.train = order[:n_val], order[n_val:]
        else:
            self.val, self.train = np.arange(0), np.arange(len(data))
        # validation sees a fixed random subset of each cloud (camera order is not a sample)
        self.val_points = np.random.default_rng(config.seed + 1).permutation(data.points.shape[1])[
            : config.network.points]
        self.pos = self.train[data.success[self.train]]
        self.neg = self.train[~data.success[self.train]]
        if len(self.pos) == 0:
            self.pos = np.flatnonzero(data.success)
        if len(self.neg) == 0:
            # no failures (yet): perturbed successes are then the only negatives
            self.neg = np.flatnonzero(~data.success)
        self.iteration = 0

    # -- batches ---------------------------------------------------------------------------------------
    def _turn(self, points: torch.Tensor, targets: torch.Tensor, angle: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Turn each example's canonical frame by ``angle``: the cloud and the targets together."""
        return _rotate(points, targets, angle)

    def _batch(self, index: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        n = self.config.network.points
        pts = torch.as_tensor(self.data.points[index])
        pick = torch.randint(0, pts.shape[1], (len(index), n), generator=self.torch_gen)
        pts = torch.gather(pts, 1, pick.unsqueeze(-1).expand(-1, -1, 3))
        targets = torch.as_tensor(self.data.targets[index])
        angle = (torch.rand(len(index), generator=self.torch_gen) * 2 - 1) * np.deg2rad(self.config.augment_degrees)
        return self._turn(pts, targets, angle)

    def _perturb(self, targets: torch.Tensor) -> torch.Tensor:
        """Successes moved far enough to be failures: 3-8 cm on one of the :data:`SHIFT_SLOTS`
        points, or 45-180 degrees on the :data:`TURN_SLOT` direction."""
        out = targets.clone()
        g = self.torch_gen
        kind = torch.randint(0, 3, (len(out),), generator=g)
        size = (torch.rand(len(out), generator=g) * 0.5 + 0.3)  # 3-8 cm in network units
        angle = torch.rand(len(out), generator=g) * 2 * np.pi
        shift = torch.stack([torch.cos(angle), torch.sin(angle)], dim=-1) * size[:, None]
        for k, (a, b) in enumerate(self.SHIFT_SLOTS):
            out[kind == k, a:b] += shift[kind == k]
        turn = (torch.rand(len(out), generator=g) * 0.75 + 0.25) * np.pi
        turn = turn * torch.where(torch.rand(len(out), generator=g) < 0.5, -1.0, 1.0)
        a, b = self.TURN_SLOT
        e = out[:, a:b]
        c, s = torch.cos(turn), torch.sin(turn)
        rotated = torch.stack([c * e[:, 0] - s * e[:, 1], s * e[:, 0] + c * e[:, 1]], dim=-1)
        out[:, a:b] = torch.where((kind == 2)[:, None], rotated, e)
        return out

    def step(self) -> dict[str, float]:
        cfg = self.config
        half = cfg.batch // 2
        pos = self.rng.choice(self.pos, size=cfg.batch, replace=len(self.pos) < cfg.batch)
        pts, tri = self._batch(pos)
        self.model.cvae.train()
        loss, parts = self.model.cvae.loss(pts, tri, cfg.kl_weight, self.torch_gen)
        self.opt_cvae.zero_grad()
        loss.backward()
        self.opt_cvae.step()

        pos_e = self.rng.choice(self.pos, size=half, replace=len(self.pos) < half)
        p_pts, p_tri = self._batch(pos_e)
        k = int(round(cfg.perturb_fraction * half)) if len(self.neg) else half
        if len(self.neg):
            neg_e = self.rng.choice(self.neg, size=half, replace=len(self.neg) < half)
            n_pts, n_tri = self._batch(neg_e)
        else:
            n_pts, n_tri = p_pts[:0], p_tri[:0]
        if k:
            # swap part of the negative half for perturbed copies of successes
            s_pts, s_tri = self._batch(self.rng.choice(self.pos, size=k))
            n_pts = torch.cat([n_pts[k:], s_pts])
            n_tri = torch.cat([n_tri[k:], self._perturb(s_tri)])
        half_neg = len(n_pts)
        pts = torch.cat([p_pts, n_pts])
        tri = torch.cat([p_tri, n_tri]).unsqueeze(1)
        labels = torch.cat([torch.ones(half), torch.zeros(half_neg)])
        self.model.evaluator.train()
        logits = self.model.evaluator(pts, tri)[:, 0]
        eval_loss = torch.nn.functional.binary_cross_entropy_with_logits(logits, labels)
        self.opt_eval.zero_grad()
        eval_loss.backward()
        self.opt_eval.step()
        self.iteration += 1
        accuracy = float(((logits > 0).float() == labels).float().mean())
        return {"cvae_loss": float(loss.detach()), "reconstruction": parts["reconstruction"], "kl": parts["kl"],
                "evaluator_loss": float(eval_loss.detach()), "evaluator_train_accuracy": accuracy}

    @torch.no_grad()
    def validate(self) -> dict[str, float]:
        if len(self.val) == 0:
            return {}
        scores, labels, recon = [], [], []
        for start in range(0, len(self.val), 64):
            index = self.val[start:start + 64]
            pts = torch.as_tensor(self.data.points[index][:, self.val_points])
            tri = torch.as_tensor(self.data.targets[index])
            self.model.evaluator.eval()
            scores.append(torch.sigmoid(self.model.evaluator(pts, tri.unsqueeze(1))[:, 0]).numpy())
            labels.append(self.data.success[index])
            ok = self.data.success[index]
            if ok.any():
                self.model.cvae.eval()
                _, feature = self.model.cvae.backbone(pts[ok])
                mu, _ = self.model.cvae.encode(feature, tri[ok])
                recon.append((self.model.cvae.decode(feature, mu) - tri[ok]).abs().sum(-1).numpy())
        scores_a, labels_a = np.concatenate(scores), np.concatenate(labels)
        out = {"val_evaluator_accuracy": float(((scores_a > 0.5) == labels_a).mean()),
               "val_evaluator_auc": roc_auc(labels_a, scores_a)}
        if recon:
            out["val_reconstruction"] = float(np.concatenate(recon).mean())
        return out

    def warm_start(self, checkpoint: Path) -> None:
        """Start from another checkpoint's weights (the previous self-supervised round)."""
        previous = self.MODEL.load(checkpoint, self.config.task)
        if previous.config != self.config.network:
            raise KetoError(f"cannot warm-start from {checkpoint}: its network config differs")
        self.model.cvae.load_state_dict(previous.cvae.state_dict())
        self.model.evaluator.load_state_dict(previous.evaluator.state_dict())
        self.iteration = int(previous.meta.get("iterations_done", 0))

    # -- checkpoints -----------------------------------------------------------------------------------
    def save(self) -> None:
        from safetensors.torch import save_file

        self.model.meta["iterations_done"] = self.iteration
        self.model.save(self.out)
        tensors: dict[str, torch.Tensor] = {"torch_rng": self.torch_gen.get_state()}
        steps: dict[str, int] = {}
        for name, opt in (("cvae", self.opt_cvae), ("evaluator", self.opt_eval)):
            for i, state in opt.state_dict()["state"].items():
                tensors[f"{name}.{i}.exp_avg"] = state["exp_avg"].contiguous()
                tensors[f"{name}.{i}.exp_avg_sq"] = state["exp_avg_sq"].contiguous()
                steps[f"{name}.{i}"] = int(state["step"])
        tmp = self.out / "train_state.safetensors.tmp"
        save_file(tensors, str(tmp))
        tmp.replace(self.out / "train_state.safetensors")
        state = {"iteration": self.iteration, "steps": steps, "numpy_rng": self.rng.bit_generator.state,
                 "config": self.config.to_dict(), "data_hash": self.data.digest}
        (self.out / "train_state.json").write_text(json.dumps(state, indent=2) + "\n")

    def restore(self) -> None:
        from safetensors.torch import load_file

        state_path = self.out / "train_state.json"
        if not state_path.is_file():
            raise KetoError(f"cannot resume: {state_path} is missing")
        state = json.loads(state_path.read_text())
        if state.get("data_hash") != self.data.digest:
            raise KetoError(f"cannot resume {self.out}: it was trained on other data "
                            f"(hash {state.get('data_hash')}, now {self.data.digest})")
        if state.get("config", {}).get("network") != self.config.network.to_dict():
            raise KetoError(f"cannot resume {self.out}: the network config differs")
        loaded = self.MODEL.load(self.out, self.config.task)
        self.model.cvae.load_state_dict(loaded.cvae.state_dict())
        self.model.evaluator.load_state_dict(loaded.evaluator.state_dict())
        tensors = load_file(str(self.out / "train_state.safetensors"))
        for name, opt in (("cvae", self.opt_cvae), ("evaluator", self.opt_eval)):
            sd = opt.state_dict()
            params = sd["param_groups"][0]["params"]
            sd["state"] = {i: {"step": torch.tensor(float(state["steps"][f"{name}.{i}"])),
                               "exp_avg": tensors[f"{name}.{i}.exp_avg"],
                               "exp_avg_sq": tensors[f"{name}.{i}.exp_avg_sq"]}
                           for i in params if f"{name}.{i}" in state["steps"]}
            opt.load_state_dict(sd)
        self.torch_gen.set_state(tensors["torch_rng"])
        self.rng.bit_generator.state = state["numpy_rng"]
        self.iteration = int(state["iteration"])

    # -- the loop --------------------------------------------------------------------------------------
    def run(self, progress: bool = True, resume: bool = False) -> dict[str, float]:
        from tqdm import tqdm

        if self.out is None:
            raise KetoError("training needs an output folder for its checkpoints")
        torch.set_num_threads(self.config.threads)
        self.out.mkdir(parents=True, exist_ok=True)
        if resume:
            self.restore()
        writer = _EventWriter(self.out)
        metrics_path = self.out / "metrics.csv"
        fields = ["iteration", "seconds", "cvae_loss", "reconstruction", "kl", "evaluator_loss",
                  "evaluator_train_accuracy", "val_evaluator_accuracy", "val_evaluator_auc", "val_reconstruction"]
        new_file = not metrics_path.exists() or not resume
        handle = metrics_path.open("w" if new_file else "a", newline="")
        log = csv.DictWriter(handle, fieldnames=fields)
        if new_file:
            log.writeheader()
        start = time.perf_counter()
        last: dict[str, float] = {}
        bar = tqdm(total=self.config.iterations, initial=self.iteration, desc=f"train {self.config.task}",
                   unit="it", disable=not progress, dynamic_ncols=True, leave=False)
        try:
            while self.iteration < self.config.iterations:
                last = self.step()
                bar.update(1)
                if self.iteration % self.config.eval_every == 0 or self.iteration == self.config.iterations:
                    last.update(self.validate())
                    row = {"iteration": self.iteration, "seconds": round(time.perf_counter() - start, 3), **last}
                    log.writerow({k: row.get(k, "") for k in fields})
                    handle.flush()
                    writer.scalars(self.iteration, last)
                    bar.set_postfix({k: f"{v:.3f}" for k, v in last.items() if k.startswith("val_")})
                    self.save()
        finally:
            bar.close()
            handle.close()
            writer.close()
        return last


class _EventWriter:
    """TensorBoard scalars when tensorboardX is installed; a no-op otherwise (the CSV always exists)."""

    def __init__(self, folder: Path) -> None:
        try:
            from tensorboardX import SummaryWriter
        except ImportError:
            self.writer = None
        else:
            self.writer = SummaryWriter(str(folder / "tensorboard"))

    def scalars(self, step: int, values: dict[str, float]) -> None:
        if self.writer is not None:
            for key, value in values.items():
                if np.isfinite(value):  # an undefined AUC (one class in the split) is left out
                    self.writer.add_scalar(key, value, step)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
