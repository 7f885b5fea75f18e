"""The keypoint generator's networks: a PointNet backbone, a CVAE proposal net and an evaluator.

All three work in the canonical tool frame (:mod:`keto.models.frame`). A keypoint triple is eight
numbers there: grasp point (3), function point (3), unit effect direction in the plane (2).

* :class:`PointNet` maps a cloud (B, N, 3) to per-point features (B, N, F) and a global feature
  (B, F) by a shared MLP and a max pool. It has no normalisation layers: nothing depends on
  batch statistics, so one candidate's score never depends on the others (the authors' batch
  norm used batch moments at inference).
* :class:`KeypointCVAE` (Sec. IV-C): the encoder sees the cloud feature and a successful triple
  and gives a Gaussian over a small latent; the decoder maps the cloud feature and a latent sample
  to a triple. Trained with l1 reconstruction plus a weighted KL term; at inference it decodes
  ``B = 256`` latent samples into candidates.
* :class:`KeypointEvaluator` scores (cloud, triple) -> logit of success. Besides the global
  feature it pools the per-point features of the cloud's neighbourhood of the grasp and of the
  function point, so the score sees the local geometry where the tool is held and where it acts.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

TRIPLE = 8


@dataclass(frozen=True)
class NetConfig:
    """Architecture. The default trains in minutes on two CPU cores; ``paper()`` is the paper's size."""

    widths: tuple[int, ...] = (64, 128, 128)
    latent: int = 4
    hidden: int = 256
    neighbours: int = 32
    points: int = 256  # points per cloud fed to the networks (subsampled from the 1024)

    def __post_init__(self) -> None:
        whole = lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 1  # noqa: E731
        if not isinstance(self.widths, tuple) or not self.widths or not all(whole(w) for w in self.widths):
            raise ValueError(f"network widths must be a non-empty list of positive whole numbers, got {self.widths!r}")
        for name in ("latent", "hidden", "neighbours", "points"):
            if not whole(getattr(self, name)):
                raise ValueError(f"network {name} must be a positive whole number, got {getattr(self, name)!r}")

    @staticmethod
    def paper() -> NetConfig:
        return NetConfig(widths=(64, 128, 1024), latent=2, hidden=512, neighbours=64, points=1024)

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @staticmethod
    def from_dict(d: dict) -> NetConfig:
        d = dict(d)
        if not isinstance(d.get("widths"), list):
            raise ValueError(f"network widths must be a list, got {d.get('widths')!r}")
        d["widths"] = tuple(d["widths"])
        return NetConfig(**d)


def mlp(sizes: list[int], last_activation: bool = False) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2 or last_activation:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class PointNet(nn.Module):
    def __init__(self, widths: tuple[int, ...]) -> None:
        super().__init__()
        self.shared = mlp([3, *widths], last_activation=True)
        self.width = widths[-1]

    def forward(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        per_point = self.shared(points)
        return per_point, per_point.amax(dim=1)


class ConditionalVAE(nn.Module):
    """A CVAE over ``SIZE``-number vectors conditioned on the cloud's PointNet feature.

    Subclasses set ``SIZE`` and ``finish`` (what makes a raw decoder output valid, such as
    normalising a direction); the keypoint generator and the End-to-End baseline share the rest.
    """

    SIZE: int = TRIPLE

    def __init__(self, config: NetConfig) -> None:
        super().__init__()
        self.config = config
        f, h, z = config.widths[-1], config.hidden, config.latent
        self.backbone = PointNet(config.widths)
        self.encoder = mlp([f + self.SIZE, h, h, 2 * z])
        self.decoder = mlp([f + z, h, h, self.SIZE])

    def finish(self, out: torch.Tensor) -> torch.Tensor:
        return out

    def encode(self, feature: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mu, log_var = self.encoder(torch.cat([feature, target], dim=-1)).chunk(2, dim=-1)
        return mu, log_var.clamp(-10, 10)

    def decode(self, feature: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return self.finish(self.decoder(torch.cat([feature, z], dim=-1)))

    def loss(self, points: torch.Tensor, target: torch.Tensor, kl_weight: float,
             generator: torch.Generator | None = None) -> tuple[torch.Tensor, dict]:
        _, feature = self.backbone(points)
        mu, log_var = self.encode(feature, target)
        # the noise comes from the trainer's own generator, which a resumed run restores
        eps = torch.randn(mu.shape, generator=generator, dtype=mu.dtype)
        z = mu + eps * (0.5 * log_var).exp()
        recon = self.decode(feature, z)
        l1 = (recon - target).abs().sum(dim=-1).mean()
        kl = 0.5 * (mu.pow(2) + log_var.exp() - log_var - 1).sum(dim=-1).mean()
        return l1 + kl_weight * kl, {"reconstruction": float(l1.detach()), "kl": float(kl.detach())}

    @torch.no_grad()
    def sample(self, points: torch.Tensor, count: int, generator: torch.Generator) -> torch.Tensor:
        """(count, SIZE) candidates for one cloud (1, N, 3)."""
        _, feature = self.backbone(points)
        z = torch.randn(count, self.config.latent, generator=generator)
        return self.decode(feature.expand(count, -1), z)


class KeypointCVAE(ConditionalVAE):
    """Keypoint triples: grasp (3), function (3), unit effect direction (2)."""

    SIZE = TRIPLE

    def finish(self, out: torch.Tensor) -> torch.Tensor:
        effect = nn.functional.normalize(out[..., 6:8], dim=-1)
        return torch.cat([out[..., :6], effect], dim=-1)


class KeypointEvaluator(nn.Module):
    """Logit of success of (cloud, candidate): the global cloud feature, the cloud's local
    features pooled around the candidate's points, and the candidate vector itself."""

    #: length of a candidate vector (a canonical triple)
    TARGET = TRIPLE
    #: where the candidate's points sit in its vector: the grasp point and the function point
    CENTRES: tuple[tuple[int, int], ...] = ((0, 3), (3, 6))

    def __init__(self, config: NetConfig) -> None:
        super().__init__()
        self.config = config
        f, h = config.widths[-1], config.hidden
        self.backbone = PointNet(config.widths)
        self.local = mlp([f + 3, f], last_activation=True)
        self.head = mlp([(1 + len(self.CENTRES)) * f + self.TARGET, h, h // 2, 1])

    def _pool_near(self, points: torch.Tensor, projected: torch.Tensor, centre: torch.Tensor) -> torch.Tensor:
        """Max-pooled local features of the points nearest ``centre`` (B, C, 3) -> (B, C, F).

        The local layer is max over the k nearest points of ReLU(W_f f_i + W_r (p_i - c) + b).
        Because W_r (p_i - c) = W_r p_i - W_r c and ReLU is monotone, this equals
        ReLU(max_i (W_f f_i + W_r p_i) - W_r c + b): the per-point part (``projected``) is computed
        once per cloud, and each candidate costs a gather and a max instead of a layer per
        (candidate, neighbour) pair. Same numbers, a fraction of the work with 256 candidates.
        """
        k = min(self.config.neighbours, points.shape[1])
        dist = torch.cdist(centre[..., :2], points[..., :2])  # (B, C, N)
        index = dist.topk(k, dim=-1, largest=False).indices  # (B, C, k)
        b, c, _ = index.shape
        n, f = projected.shape[1], projected.shape[2]
        # row lookup by index_select: no (B, C*k, F) index tensor to build, unlike gather
        rows = (index + torch.arange(b).view(b, 1, 1) * n).reshape(-1)
        pooled = torch.index_select(projected.reshape(b * n, f), 0, rows).reshape(b, c, k, f).amax(dim=2)
        linear = self.local[0]
        return torch.relu(pooled - centre @ linear.weight[:, -3:].T + linear.bias)

    def forward(self, points: torch.Tensor, candidates: torch.Tensor) -> torch.Tensor:
        """Logits (B, C) for C candidates per cloud: points (B, N, 3), candidates (B, C, TARGET)."""
        per_point, feature = self.backbone(points)
        linear = self.local[0]
        # (B, N, F): the per-point part of the local layer, W_f f_i + W_r p_i
        projected = per_point @ linear.weight[:, :-3].T + points @ linear.weight[:, -3:].T
        near = [self._pool_near(points, projected, candidates[..., a:b]) for a, b in self.CENTRES]
        glob = feature.unsqueeze(1).expand(-1, candidates.shape[1], -1)
        return self.head(torch.cat([glob, *near, candidates], dim=-1)).squeeze(-1)


def parameter_count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
