"""The End-to-End baseline's networks (Sec. V-B): the cloud maps straight to the action.

TOG-Net style: the same PointNet encoder as KETO, but no keypoints and no QP. As in the authors'
baseline ("end-to-end action CVAE") it is a CVAE over actions plus an evaluator that scores
(cloud, action) pairs; at inference 256 latent samples are decoded, scored on their own, and the
best is executed.

Why a relative action. The env action is 7 world numbers (grasp x, y, z, yaw, final x_T, y_T,
theta_T). Learned in world coordinates it would have to be relearned for every place and turn of
the tool and of the task. So the networks see, for one trial, :data:`ACTION` = 9 numbers:

* grasp position (3) in the tool's canonical frame (:mod:`keto.models.frame`);
* grasp yaw relative to the canonical axis, as (cos, sin) (2): no wrap-around jump;
* the grasp point's final planar position relative to the target point x_t, expressed in the
  *force frame* (x along x_r - x_t) and divided by the frame scale (2);
* the final gripper yaw relative to the force direction, as (cos, sin) (2).

The first half moves with the tool, the second half with the task, so turning or shifting the
tool (or the whole scene) leaves the representation unchanged: invariance by construction, the
same argument as for KETO's canonical keypoints. :func:`action_to_relative` and
:func:`relative_to_action` convert both ways; the round trip is exact to rounding (angles come
back wrapped to (-pi, pi]).

* :class:`ActionCVAE`: encoder (cloud feature, action) -> Gaussian latent; decoder (cloud feature,
  latent) -> action, with both angle pairs normalised to unit length.
* :class:`ActionEvaluator`: logit of success from the global cloud feature, the max-pooled local
  features of the cloud around the predicted grasp point (the :class:`KeypointEvaluator`'s
  pooling, shared code), and the action vector itself.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import nn

from keto.errors import KetoError
from keto.models.checkpoint import CANDIDATES, ModelPair
from keto.models.frame import SCALE, CanonicalFrame
from keto.models.networks import ConditionalVAE, KeypointEvaluator, NetConfig, PointNet, mlp

if TYPE_CHECKING:
    from keto.training import TrainConfig

ACTION = 9


def wrap(angle: np.ndarray) -> np.ndarray:
    """Angles wrapped to (-pi, pi]."""
    return np.arctan2(np.sin(angle), np.cos(angle))


def force_heading(target: np.ndarray, receiver: np.ndarray) -> np.ndarray:
    """Heading of the force direction x_r - x_t (radians), broadcast over leading axes."""
    d = np.asarray(receiver, dtype=np.float64)[..., :2] - np.asarray(target, dtype=np.float64)[..., :2]
    return np.arctan2(d[..., 1], d[..., 0])


def _turn(xy: np.ndarray, angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], axis=-1)


def action_to_relative(frame: CanonicalFrame, action: np.ndarray, target: np.ndarray,
                       receiver: np.ndarray) -> np.ndarray:
    """(..., 7) env actions -> (..., 9) relative actions for one tool frame and one task layout."""
    action = np.asarray(action, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    phi = force_heading(target, receiver)
    grasp = frame.to_canonical(action[..., 0:3])
    g_yaw = action[..., 3] - frame.yaw
    final = _turn(action[..., 4:6] - target[..., :2], -phi) / SCALE
    f_yaw = action[..., 6] - phi
    return np.concatenate([grasp, np.stack([np.cos(g_yaw), np.sin(g_yaw)], axis=-1), final,
                           np.stack([np.cos(f_yaw), np.sin(f_yaw)], axis=-1)], axis=-1)


def relative_to_action(frame: CanonicalFrame, relative: np.ndarray, target: np.ndarray,
                       receiver: np.ndarray) -> np.ndarray:
    """(..., 9) relative actions -> (..., 7) env actions (yaws wrapped to (-pi, pi])."""
    relative = np.asarray(relative, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    phi = force_heading(target, receiver)
    grasp = frame.to_world(relative[..., 0:3])
    g_yaw = wrap(np.arctan2(relative[..., 4], relative[..., 3]) + frame.yaw)
    final = _turn(relative[..., 5:7] * SCALE, phi) + target[..., :2]
    f_yaw = wrap(np.arctan2(relative[..., 8], relative[..., 7]) + phi)
    return np.concatenate([grasp, g_yaw[..., None], final, f_yaw[..., None]], axis=-1)


def normalise_angles(action: torch.Tensor) -> torch.Tensor:
    """Both (cos, sin) pairs of (..., 9) actions scaled to unit length."""
    g = nn.functional.normalize(action[..., 3:5], dim=-1)
    f = nn.functional.normalize(action[..., 7:9], dim=-1)
    return torch.cat([action[..., 0:3], g, action[..., 5:7], f], dim=-1)


class ActionCVAE(ConditionalVAE):
    """Relative actions (9 numbers, two of them (cos, sin) pairs)."""

    SIZE = ACTION

    def finish(self, out: torch.Tensor) -> torch.Tensor:
        return normalise_angles(out)


class ActionEvaluator(nn.Module):
    def __init__(self, config: NetConfig) -> None:
        super().__init__()
        self.config = config
        f, h = config.widths[-1], config.hidden
        self.backbone = PointNet(config.widths)
        self.local = mlp([f + 3, f], last_activation=True)
        self.head = mlp([2 * f + ACTION, h, h // 2, 1])

    # the same local pooling as the keypoint evaluator (it reads self.config and self.local only)
    _pool_near = KeypointEvaluator._pool_near

    def forward(self, points: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Logits (B, C) for C candidate actions per cloud: points (B, N, 3), actions (B, C, 9)."""
        per_point, feature = self.backbone(points)
        linear = self.local[0]
        projected = per_point @ linear.weight[:, :-3].T + points @ linear.weight[:, -3:].T
        near_grasp = self._pool_near(points, projected, actions[..., 0:3])
        glob = feature.unsqueeze(1).expand(-1, actions.shape[1], -1)
        return self.head(torch.cat([glob, near_grasp, actions], dim=-1)).squeeze(-1)


# ------------------------------------------------------------------------------------- generator
FORMAT = "keto-action-generator"
FORMAT_VERSION = 1


@dataclass
class ScoredActions:
    """Candidate env actions for one observation, best first."""

    actions: np.ndarray  # (C, 7)
    scores: np.ndarray  # (C,) probability of success


class ActionGenerator(ModelPair):
    """A task's action CVAE + evaluator pair with their config (the End-to-End baseline's model)."""

    FORMAT = FORMAT
    FORMAT_VERSION = FORMAT_VERSION
    KIND = "keto action generator (End-to-End baseline)"
    CVAE = ActionCVAE
    EVALUATOR = ActionEvaluator

    # -- inference ------------------------------------------------------------------------------------
    @torch.no_grad()
    def propose(self, points: np.ndarray, target: np.ndarray, receiver: np.ndarray,
                rng: np.random.Generator, count: int = CANDIDATES) -> ScoredActions:
        """Sample ``count`` actions, score each on its own, sort best first, convert to env actions."""
        frame, canon = self.prepare(points, rng)
        generator = torch.Generator().manual_seed(int(rng.integers(2**62)))
        self.cvae.eval()
        self.evaluator.eval()
        relative = self.cvae.sample(canon, count, generator)
        logits = self.evaluator(canon, relative.unsqueeze(0))[0]
        order = torch.argsort(logits, descending=True, stable=True)
        actions = relative_to_action(frame, relative[order].double().numpy(), target, receiver)
        return ScoredActions(actions, torch.sigmoid(logits[order]).double().numpy())

    def best(self, points: np.ndarray, target: np.ndarray, receiver: np.ndarray,
             rng: np.random.Generator, count: int = CANDIDATES) -> np.ndarray:
        return self.propose(points, target, receiver, rng, count).actions[0]

    @torch.no_grad()
    def score(self, points: np.ndarray, actions: np.ndarray, target: np.ndarray, receiver: np.ndarray,
              rng: np.random.Generator) -> np.ndarray:
        """Success probabilities of given env actions (C, 7) for one observation."""
        frame, canon = self.prepare(points, rng)
        rel = torch.as_tensor(action_to_relative(frame, actions, target, receiver), dtype=torch.float32)
        self.evaluator.eval()
        return torch.sigmoid(self.evaluator(canon, rel.unsqueeze(0))[0]).double().numpy()


# -------------------------------------------------------------------------------------- training
@dataclass
class ActionData:
    """Trials in the canonical frame: clouds (N, P, 3), relative actions (N, 9), labels (N,)."""

    points: np.ndarray
    actions: np.ndarray
    success: np.ndarray
    digest: str

    @staticmethod
    def from_arrays(points: np.ndarray, action: np.ndarray, target: np.ndarray, receiver: np.ndarray,
                    success: np.ndarray, failure: np.ndarray | None = None) -> ActionData:
        """From ``keto collect`` fields; trials without a usable action or label are dropped."""
        from keto.training import UNLABELLED_FAILURES

        points = np.asarray(points, dtype=np.float64)
        action = np.asarray(action, dtype=np.float64)
        target = np.asarray(target, dtype=np.float64)
        receiver = np.asarray(receiver, dtype=np.float64)
        success = np.asarray(success, dtype=bool)
        n = len(points)
        if (points.ndim != 3 or points.shape[2] != 3 or action.shape != (n, 7) or target.shape != (n, 3)
                or receiver.shape != (n, 3) or success.shape != (n,)):
            raise KetoError(f"training data has the wrong shapes: points {points.shape}, action {action.shape}, "
                            f"target {target.shape}, receiver {receiver.shape}, success {success.shape}")
        keep = np.all(np.isfinite(action), axis=1) & np.all(np.isfinite(target), axis=1)
        keep &= np.all(np.isfinite(receiver), axis=1)
        keep &= np.linalg.norm(receiver[:, :2] - target[:, :2], axis=1) > 1e-9
        if failure is not None:
            keep &= ~np.isin(np.asarray(failure).astype(str), UNLABELLED_FAILURES)
        points, action, target, receiver, success = (a[keep] for a in (points, action, target, receiver, success))
        digest = hashlib.sha256(points.tobytes() + action.tobytes() + target.tobytes() + receiver.tobytes()
                                + success.tobytes()).hexdigest()[:16]
        canon = np.empty_like(points, dtype=np.float32)
        relative = np.empty((len(points), ACTION), dtype=np.float32)
        for i in range(len(points)):
            frame = CanonicalFrame.of(points[i])
            canon[i] = frame.to_canonical(points[i])
            relative[i] = action_to_relative(frame, action[i], target[i], receiver[i])
        return ActionData(canon, relative, success, digest)

    def __len__(self) -> int:
        return len(self.success)


def _rotate_pair(xy: torch.Tensor, c: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    return torch.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], dim=-1)


class ActionTrainer:
    """Trains one :class:`ActionGenerator` with the keypoint trainer's recipe (:mod:`keto.training`).

    The CVAE learns from successes; the evaluator from balanced batches (half successes, half
    failures, ``perturb_fraction`` of the failures replaced by perturbed successes: grasp or final
    position moved 3-8 cm, or the final yaw turned 45-180 degrees). Every example gets a small
    random turn of its canonical frame (cloud, grasp position and grasp yaw turn together; the
    final pose lives in the force frame and is untouched) and a random subset of its points.
    Everything random comes from the config's seed, so a run is reproducible.
    """

    def __init__(self, config: TrainConfig, data: ActionData, out: Path | None = None,
                 meta: dict[str, Any] | None = None) -> None:
        if data.success.sum() < 1:
            raise KetoError("need at least one successful trial to train (the CVAE learns from successes)")
        self.config, self.data, self.out = config, data, None if out is None else Path(out)
        torch.manual_seed(config.seed)
        self.model = ActionGenerator(config.task, config.network,
                                     {"training": config.to_dict(), "data_hash": data.digest, **(meta or {})})
        self.opt_cvae = torch.optim.Adam(self.model.cvae.parameters(), lr=config.lr)
        self.opt_eval = torch.optim.Adam(self.model.evaluator.parameters(), lr=config.lr)
        self.rng = np.random.default_rng(config.seed)
        self.torch_gen = torch.Generator().manual_seed(config.seed)
        self.pos = np.flatnonzero(data.success)
        self.neg = np.flatnonzero(~data.success)
        self.iteration = 0

    def _batch(self, index: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        n = self.config.network.points
        pts = torch.as_tensor(self.data.points[index])
        pick = torch.randint(0, pts.shape[1], (len(index), n), generator=self.torch_gen)
        pts = torch.gather(pts, 1, pick.unsqueeze(-1).expand(-1, -1, 3))
        act = torch.as_tensor(self.data.actions[index])
        angle = (torch.rand(len(index), generator=self.torch_gen) * 2 - 1) * np.deg2rad(self.config.augment_degrees)
        c, s = torch.cos(angle), torch.sin(angle)
        pts = torch.cat([_rotate_pair(pts[..., :2], c[:, None], s[:, None]), pts[..., 2:]], dim=-1)
        act = torch.cat([_rotate_pair(act[:, 0:2], c, s), act[:, 2:3], _rotate_pair(act[:, 3:5], c, s),
                         act[:, 5:]], dim=-1)
        return pts, act

    def _perturb(self, actions: torch.Tensor) -> torch.Tensor:
        out = actions.clone()
        g = self.torch_gen
        kind = torch.randint(0, 3, (len(out),), generator=g)
        size = torch.rand(len(out), generator=g) * 0.5 + 0.3  # 3-8 cm in network units
        angle = torch.rand(len(out), generator=g) * 2 * np.pi
        shift = torch.stack([torch.cos(angle), torch.sin(angle)], dim=-1) * size[:, None]
        out[kind == 0, 0:2] += shift[kind == 0]
        out[kind == 1, 5:7] += shift[kind == 1]
        turn = (torch.rand(len(out), generator=g) * 0.75 + 0.25) * np.pi
        turn = turn * torch.where(torch.rand(len(out), generator=g) < 0.5, -1.0, 1.0)
        rotated = _rotate_pair(out[:, 7:9], torch.cos(turn), torch.sin(turn))
        out[:, 7:9] = torch.where((kind == 2)[:, None], rotated, out[:, 7:9])
        return out

    def step(self) -> dict[str, float]:
        cfg = self.config
        half = cfg.batch // 2
        pts, act = self._batch(self.rng.choice(self.pos, size=cfg.batch, replace=len(self.pos) < cfg.batch))
        self.model.cvae.train()
        loss, parts = self.model.cvae.loss(pts, act, cfg.kl_weight, self.torch_gen)
        self.opt_cvae.zero_grad()
        loss.backward()
        self.opt_cvae.step()

        p_pts, p_act = self._batch(self.rng.choice(self.pos, size=half, replace=len(self.pos) < half))
        if len(self.neg):
            n_pts, n_act = self._batch(self.rng.choice(self.neg, size=half, replace=len(self.neg) < half))
            k = int(round(cfg.perturb_fraction * half))
        else:  # no failures yet: perturbed successes are the only negatives
            n_pts, n_act, k = p_pts[:0], p_act[:0], half
        if k:
            s_pts, s_act = self._batch(self.rng.choice(self.pos, size=k))
            n_pts = torch.cat([n_pts[k:], s_pts])
            n_act = torch.cat([n_act[k:], self._perturb(s_act)])
        labels = torch.cat([torch.ones(half), torch.zeros(len(n_pts))])
        self.model.evaluator.train()
        logits = self.model.evaluator(torch.cat([p_pts, n_pts]), torch.cat([p_act, n_act]).unsqueeze(1))[:, 0]
        eval_loss = nn.functional.binary_cross_entropy_with_logits(logits, labels)
        self.opt_eval.zero_grad()
        eval_loss.backward()
        self.opt_eval.step()
        self.iteration += 1
        accuracy = float(((logits > 0).float() == labels).float().mean())
        return {"cvae_loss": float(loss.detach()), "reconstruction": parts["reconstruction"], "kl": parts["kl"],
                "evaluator_loss": float(eval_loss.detach()), "evaluator_train_accuracy": accuracy}

    def run(self) -> dict[str, float]:
        """All iterations, then the checkpoint is saved to ``out`` (when given)."""
        torch.set_num_threads(self.config.threads)
        last: dict[str, float] = {}
        while self.iteration < self.config.iterations:
            last = self.step()
        if self.out is not None:
            self.model.meta["iterations_done"] = self.iteration
            self.model.save(self.out)
        return last


def load_action_trials(folders: list[Path]) -> ActionData:
    """All labelled trials of the given ``keto collect`` dataset folders, as End-to-End training data."""
    from keto.data import open_dataset

    fields = ("points", "action", "target", "receiver", "success", "failure")
    parts: dict[str, list[np.ndarray]] = {k: [] for k in fields}
    for folder in folders:
        arrays = open_dataset(folder).arrays()
        if len(arrays["seed"]) == 0:
            continue
        for k in fields:
            parts[k].append(arrays[k])
    if not parts["points"]:
        raise KetoError(f"no trials in {', '.join(map(str, folders))}")
    return ActionData.from_arrays(*(np.concatenate(parts[k]) for k in fields))
