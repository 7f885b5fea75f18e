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

import numpy as np
import torch
from torch import nn

from keto.errors import KetoError
from keto.models.checkpoint import CANDIDATES, ModelPair
from keto.models.frame import SCALE, CanonicalFrame
from keto.models.networks import ConditionalVAE, KeypointEvaluator
from keto.training import Trainer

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


class ActionEvaluator(KeypointEvaluator):
    """The keypoint evaluator's network on actions: global feature, local features pooled around
    the grasp position, and the action vector."""

    TARGET = ACTION
    CENTRES = ((0, 3),)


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

    @property
    def targets(self) -> np.ndarray:
        """What the networks learn to produce and score: the relative actions."""
        return self.actions

    def __len__(self) -> int:
        return len(self.success)


def _rotate_pair(xy: torch.Tensor, c: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    return torch.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], dim=-1)


class ActionTrainer(Trainer):
    """Trains one :class:`ActionGenerator` with the keypoint trainer's recipe (:class:`keto.training.Trainer`).

    The CVAE learns from successes; the evaluator from balanced batches (half successes, half
    failures, ``perturb_fraction`` of the failures replaced by perturbed successes: grasp or final
    position moved 3-8 cm, or the final yaw turned 45-180 degrees). Every example gets a small
    random turn of its canonical frame (cloud, grasp position and grasp yaw turn together; the
    final pose lives in the force frame and is untouched) and a random subset of its points.
    Everything random comes from the config's seed, so a run is reproducible.

    It trains on every trial (no validation split): the measured End-to-End models were
    trained that way, and holding out a tenth would change them.
    """

    MODEL = ActionGenerator
    VALIDATES = False
    SHIFT_SLOTS = ((0, 2), (5, 7))  # grasp position, final position
    TURN_SLOT = (7, 9)  # final yaw (cos, sin)

    def _turn(self, points: torch.Tensor, actions: torch.Tensor, angle: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        c, s = torch.cos(angle), torch.sin(angle)
        points = torch.cat([_rotate_pair(points[..., :2], c[:, None], s[:, None]), points[..., 2:]], dim=-1)
        actions = torch.cat([_rotate_pair(actions[:, 0:2], c, s), actions[:, 2:3], _rotate_pair(actions[:, 3:5], c, s),
                             actions[:, 5:]], dim=-1)
        return points, actions


def load_action_trials(folders: list[Path]) -> ActionData:
    """All labelled trials of the given ``keto collect`` dataset folders, as End-to-End training data."""
    from keto.data.store import stack_arrays

    fields = ("points", "action", "target", "receiver", "success", "failure")
    arrays, _ = stack_arrays(folders, fields)
    return ActionData.from_arrays(*(arrays[k] for k in fields))
