"""The keypoint generator: propose with the CVAE, score with the evaluator, keep the best.

Checkpoints are a ``model.safetensors`` file (tensors only: nothing on the load path can run
code, unlike pickle) beside a ``config.json`` that records the architecture, the frame scale, the
task, a hash of the training data and the keto version. Loading checks both against each other
and fails with a one-line :class:`~keto.errors.KetoError` on any mismatch.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from keto import __version__
from keto.errors import KetoError
from keto.keypoints import Keypoints
from keto.models.frame import SCALE, CanonicalFrame
from keto.models.networks import KeypointCVAE, KeypointEvaluator, NetConfig

CANDIDATES = 256
FORMAT = "keto-keypoint-generator"
FORMAT_VERSION = 1
EFFECT_LENGTH = 0.05


def triples_to_canonical(frame: CanonicalFrame, keypoints: np.ndarray) -> np.ndarray:
    """(..., 3, 3) world rows grasp/function/effect -> (..., 8) canonical triples."""
    g = frame.to_canonical(keypoints[..., 0, :])
    f = frame.to_canonical(keypoints[..., 1, :])
    e = frame.direction_to_canonical(keypoints[..., 2, :2] - keypoints[..., 1, :2])
    e = e / np.maximum(np.linalg.norm(e, axis=-1, keepdims=True), 1e-9)
    return np.concatenate([g, f, e], axis=-1)


def triples_to_world(frame: CanonicalFrame, triples: np.ndarray) -> np.ndarray:
    """(..., 8) canonical triples -> (..., 3, 3) world rows grasp/function/effect point."""
    g = frame.to_world(triples[..., 0:3])
    f = frame.to_world(triples[..., 3:6])
    e = frame.direction_to_world(triples[..., 6:8])
    e = e / np.maximum(np.linalg.norm(e, axis=-1, keepdims=True), 1e-9)
    effect = f + EFFECT_LENGTH * np.concatenate([e, np.zeros(e.shape[:-1] + (1,))], axis=-1)
    return np.stack([g, f, effect], axis=-2)


@dataclass
class Scored:
    """Candidates for one cloud, best first."""

    keypoints: np.ndarray  # (C, 3, 3) world
    scores: np.ndarray  # (C,) probability of success


class KeypointGenerator:
    """A task's CVAE + evaluator pair with their config."""

    def __init__(self, task: str, config: NetConfig | None = None, meta: dict[str, Any] | None = None) -> None:
        self.task = task
        self.config = config or NetConfig()
        self.cvae = KeypointCVAE(self.config)
        self.evaluator = KeypointEvaluator(self.config)
        self.meta = dict(meta or {})

    # -- inference ------------------------------------------------------------------------------------
    def prepare(self, points: np.ndarray, rng: np.random.Generator) -> tuple[CanonicalFrame, torch.Tensor]:
        points = np.asarray(points, dtype=np.float64)
        frame = CanonicalFrame.of(points)
        n = self.config.points
        index = rng.choice(len(points), size=n, replace=len(points) < n)
        canon = torch.as_tensor(frame.to_canonical(points[index]), dtype=torch.float32)
        return frame, canon.unsqueeze(0)

    @torch.no_grad()
    def propose(self, points: np.ndarray, rng: np.random.Generator, count: int = CANDIDATES) -> Scored:
        """Sample ``count`` triples, score each on its own, and sort them best first."""
        frame, canon = self.prepare(points, rng)
        generator = torch.Generator().manual_seed(int(rng.integers(2**62)))
        self.cvae.eval()
        self.evaluator.eval()
        triples = self.cvae.sample(canon, count, generator)
        logits = self.evaluator(canon, triples.unsqueeze(0))[0]
        order = torch.argsort(logits, descending=True, stable=True)
        world = triples_to_world(frame, triples[order].double().numpy())
        return Scored(world, torch.sigmoid(logits[order]).double().numpy())

    def best(self, points: np.ndarray, rng: np.random.Generator, count: int = CANDIDATES) -> Keypoints:
        scored = self.propose(points, rng, count)
        g, f, e = scored.keypoints[0]
        yaw = float(np.arctan2(f[1] - g[1], f[0] - g[0]))
        return Keypoints(g, yaw, f, e)

    @torch.no_grad()
    def score(self, points: np.ndarray, keypoints: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Success probabilities of given world triples (C, 3, 3) for one cloud."""
        frame, canon = self.prepare(points, rng)
        triples = torch.as_tensor(triples_to_canonical(frame, keypoints), dtype=torch.float32)
        self.evaluator.eval()
        return torch.sigmoid(self.evaluator(canon, triples.unsqueeze(0))[0]).double().numpy()

    # -- checkpoints ----------------------------------------------------------------------------------
    def state(self) -> dict[str, torch.Tensor]:
        out = {f"cvae.{k}": v for k, v in self.cvae.state_dict().items()}
        out.update({f"evaluator.{k}": v for k, v in self.evaluator.state_dict().items()})
        return {k: v.detach().contiguous() for k, v in out.items()}

    def save(self, folder: Path) -> Path:
        from safetensors.torch import save_file

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        config = {"format": FORMAT, "format_version": FORMAT_VERSION, "keto_version": __version__,
                  "task": self.task, "network": self.config.to_dict(), "frame_scale": SCALE,
                  "candidates": CANDIDATES, **self.meta}
        tmp = folder / "model.safetensors.tmp"
        save_file(self.state(), str(tmp))
        tmp.replace(folder / "model.safetensors")
        (folder / "config.json").write_text(json.dumps(config, indent=2) + "\n")
        return folder

    @staticmethod
    def load(folder: Path, task: str | None = None) -> KeypointGenerator:
        """Load and validate a checkpoint folder (``config.json`` + ``model.safetensors``)."""
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        folder = Path(folder)
        config_path, weights_path = folder / "config.json", folder / "model.safetensors"
        if not folder.is_dir():
            raise KetoError(f"checkpoint {folder} is not a folder (expected config.json + model.safetensors)")
        for path in (config_path, weights_path):
            if not path.is_file():
                raise KetoError(f"checkpoint {folder}: {path.name} is missing")
        try:
            config = json.loads(config_path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise KetoError(f"checkpoint {config_path}: not valid JSON ({err.msg if hasattr(err, 'msg') else err})") from None
        if not isinstance(config, dict) or config.get("format") != FORMAT:
            raise KetoError(f"checkpoint {config_path}: not a keto keypoint generator")
        if config.get("format_version") != FORMAT_VERSION:
            raise KetoError(f"checkpoint {config_path}: format version {config.get('format_version')} "
                            f"is not {FORMAT_VERSION}")
        if config.get("frame_scale") != SCALE:
            raise KetoError(f"checkpoint {config_path}: frame scale {config.get('frame_scale')} is not {SCALE}")
        if not isinstance(config.get("task"), str):
            raise KetoError(f"checkpoint {config_path}: no task named")
        if task is not None and config.get("task") != task:
            raise KetoError(f"checkpoint {folder} is for task {config.get('task')!r}, not {task!r}")
        try:
            net = NetConfig.from_dict(config["network"])
        except (KeyError, TypeError, ValueError) as err:
            raise KetoError(f"checkpoint {config_path}: bad network config ({str(err).splitlines()[0]})") from None
        meta = {k: v for k, v in config.items()
                if k not in ("format", "format_version", "keto_version", "task", "network", "frame_scale", "candidates")}
        model = KeypointGenerator(config["task"], net, meta)
        try:
            tensors = load_file(str(weights_path))
        except (SafetensorError, OSError, ValueError) as err:
            raise KetoError(f"checkpoint {weights_path}: unreadable weights ({str(err).splitlines()[0]})") from None
        expected = model.state()
        missing = sorted(set(expected) - set(tensors))
        extra = sorted(set(tensors) - set(expected))
        if missing or extra:
            raise KetoError(f"checkpoint {weights_path}: tensors do not match the config "
                            f"({len(missing)} missing, {len(extra)} unexpected, e.g. {(missing or extra)[0]})")
        for key, value in tensors.items():
            if value.shape != expected[key].shape:
                raise KetoError(f"checkpoint {weights_path}: {key} has shape {tuple(value.shape)}, "
                                f"the config needs {tuple(expected[key].shape)}")
            if not torch.isfinite(value).all():
                raise KetoError(f"checkpoint {weights_path}: {key} holds NaN or infinite values")
        model.cvae.load_state_dict({k[5:]: v for k, v in tensors.items() if k.startswith("cvae.")})
        model.evaluator.load_state_dict({k[10:]: v for k, v in tensors.items() if k.startswith("evaluator.")})
        return model
