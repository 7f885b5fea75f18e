"""What the keypoint generator and the End-to-End action generator share: a proposal CVAE and
an evaluator on canonical clouds, saved as a checkpoint folder.

A checkpoint is ``model.safetensors`` (tensors only: nothing on the load path can run code,
unlike pickle) beside ``config.json`` (format, version, architecture, frame scale, task, and
whatever the trainer records: training config, data hash, keto version). Loading checks both
against each other and fails with a one-line :class:`~keto.errors.KetoError` on any mismatch.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch

from keto import __version__
from keto.errors import KetoError
from keto.formats import check_format
from keto.models.frame import SCALE, CanonicalFrame
from keto.models.networks import NetConfig

CANDIDATES = 256
_RESERVED = ("format", "format_version", "keto_version", "task", "network", "frame_scale", "candidates")


class ModelPair:
    """A task's CVAE + evaluator with their config; subclasses name the format and the networks."""

    FORMAT: ClassVar[str]
    FORMAT_VERSION: ClassVar[int] = 1
    KIND: ClassVar[str]  # how a wrong file is described: "not a <KIND>"
    CVAE: ClassVar[type[torch.nn.Module]]
    EVALUATOR: ClassVar[type[torch.nn.Module]]

    def __init__(self, task: str, config: NetConfig | None = None, meta: dict[str, Any] | None = None) -> None:
        self.task = task
        self.config = config or NetConfig()
        self.cvae = self.CVAE(self.config)
        self.evaluator = self.EVALUATOR(self.config)
        self.meta = dict(meta or {})

    def prepare(self, points: np.ndarray, rng: np.random.Generator) -> tuple[CanonicalFrame, torch.Tensor]:
        """The cloud's canonical frame and a (1, P, 3) tensor of P points drawn from it."""
        points = np.asarray(points, dtype=np.float64)
        frame = CanonicalFrame.of(points)
        n = self.config.points
        index = rng.choice(len(points), size=n, replace=len(points) < n)
        canon = torch.as_tensor(frame.to_canonical(points[index]), dtype=torch.float32)
        return frame, canon.unsqueeze(0)

    # -- checkpoints ----------------------------------------------------------------------------------
    def state(self) -> dict[str, torch.Tensor]:
        out = {f"cvae.{k}": v for k, v in self.cvae.state_dict().items()}
        out.update({f"evaluator.{k}": v for k, v in self.evaluator.state_dict().items()})
        return {k: v.detach().contiguous() for k, v in out.items()}

    def save(self, folder: Path) -> Path:
        from safetensors.torch import save_file

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        config = {"format": self.FORMAT, "format_version": self.FORMAT_VERSION, "keto_version": __version__,
                  "task": self.task, "network": self.config.to_dict(), "frame_scale": SCALE,
                  "candidates": CANDIDATES, **self.meta}
        tmp = folder / "model.safetensors.tmp"
        save_file(self.state(), str(tmp))
        tmp.replace(folder / "model.safetensors")
        (folder / "config.json").write_text(json.dumps(config, indent=2) + "\n")
        return folder

    @classmethod
    def load(cls, folder: Path, task: str | None = None):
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
            raise KetoError(f"checkpoint {config_path}: not valid JSON "
                            f"({err.msg if hasattr(err, 'msg') else str(err).splitlines()[0]})") from None
        check_format(config, cls.FORMAT, cls.FORMAT_VERSION, f"checkpoint {config_path}", cls.KIND)
        if config.get("frame_scale") != SCALE:
            raise KetoError(f"checkpoint {config_path}: frame scale {config.get('frame_scale')} is not {SCALE}")
        if not isinstance(config.get("task"), str):
            raise KetoError(f"checkpoint {config_path}: no task named")
        if task is not None and config["task"] != task:
            raise KetoError(f"checkpoint {folder} is for task {config['task']!r}, not {task!r}")
        try:
            net = NetConfig.from_dict(config["network"])
        except (KeyError, TypeError, ValueError) as err:
            raise KetoError(f"checkpoint {config_path}: bad network config ({str(err).splitlines()[0]})") from None
        model = cls(config["task"], net, {k: v for k, v in config.items() if k not in _RESERVED})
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
            if value.dtype != expected[key].dtype:
                raise KetoError(f"checkpoint {weights_path}: {key} is {value.dtype}, not {expected[key].dtype}")
            if not torch.isfinite(value).all():
                raise KetoError(f"checkpoint {weights_path}: {key} holds NaN or infinite values")
        model.cvae.load_state_dict({k[5:]: v for k, v in tensors.items() if k.startswith("cvae.")})
        model.evaluator.load_state_dict({k[10:]: v for k, v in tensors.items() if k.startswith("evaluator.")})
        return model
