"""PolicyNet: preprocessing + backbone + MLP head, one module from raw pixels to action logits.

Input is float32 N x 1 x H x W with raw pixel values 0..255, exactly what the runtime feeds an
exported graph, so the preprocessing (scale, resize, channel replication, normalisation) lives
inside the model and therefore inside the ONNX graph.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from edgebc.runtime.actions import NUM_ACTIONS

from .backbones import build_backbone


class Preprocess(nn.Module):
    """raw 0..255 -> [0,1], optional resize to the backbone's size, channel replication, normalisation."""

    def __init__(
        self, input_size: int | None, channels: int, mean: float | list[float] = 0.0, std: float | list[float] = 1.0
    ):
        super().__init__()
        self.input_size = input_size
        self.channels = channels
        mean = torch.as_tensor(mean, dtype=torch.float32).reshape(1, -1, 1, 1)
        std = torch.as_tensor(std, dtype=torch.float32).reshape(1, -1, 1, 1)
        # Fold /255 and (x - mean) / std into one multiply-add.
        self.register_buffer("scale", 1.0 / (255.0 * std))
        self.register_buffer("shift", -mean / std)

    def describe(self) -> dict:
        return {
            "input": "float32 N x 1 x H x W, raw pixel values 0..255",
            "inside_graph": True,
            "steps": [
                *([f"bilinear resize to {self.input_size}x{self.input_size}"] if self.input_size else []),
                *([f"replicate to {self.channels} channels"] if self.channels > 1 else []),
                "x * scale + shift  (= (x/255 - mean) / std)",
            ],
            "scale": self.scale.flatten().tolist(),
            "shift": self.shift.flatten().tolist(),
        }

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.input_size is not None and x.shape[-1] != self.input_size:
            x = F.interpolate(x, size=(self.input_size, self.input_size), mode="bilinear", align_corners=False)
        if self.channels > 1:
            x = x.expand(-1, self.channels, -1, -1)
        return x * self.scale + self.shift


class PolicyNet(nn.Module):
    """raw path image -> logits over the four actions; ``embed`` gives the backbone features (for XGBoost)."""

    def __init__(
        self,
        backbone: str = "edgecnn",
        backbone_kwargs: dict | None = None,
        hidden: int | None = None,
        dropout: float = 0.1,
        mean: float | list[float] | None = None,
        std: float | list[float] | None = None,
    ):
        super().__init__()
        self.backbone = build_backbone(backbone, **(backbone_kwargs or {}))
        # None = the backbone's own choice (edgecnn: a 64-wide head and raw /255 scaling;
        # the reference backbones: the paper's 512 and ImageNet statistics).
        hidden = int(hidden if hidden is not None else getattr(self.backbone, "default_hidden", 512))
        mean = mean if mean is not None else getattr(self.backbone, "mean", 0.0)
        std = std if std is not None else getattr(self.backbone, "std", 1.0)
        self.config = {
            "backbone": backbone,
            "backbone_kwargs": dict(backbone_kwargs or {}),
            "hidden": hidden,
            "dropout": dropout,
            "mean": mean,
            "std": std,
        }
        self.pre = Preprocess(self.backbone.input_size, self.backbone.in_channels, mean, std)
        d = self.backbone.out_features
        self.head = nn.Sequential(
            nn.Linear(d, hidden), nn.ReLU(inplace=True), nn.Dropout(dropout), nn.Linear(hidden, NUM_ACTIONS)
        )

    @property
    def embedding_dim(self) -> int:
        return self.backbone.out_features

    def embed(self, x: torch.Tensor) -> torch.Tensor:
        return self.backbone(self.pre(x))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.embed(x))


class ProbsOutput(nn.Module):
    """Wrap a PolicyNet so it outputs softmax probabilities: the graph edge-export writes for ``onnx`` bundles."""

    def __init__(self, net: PolicyNet):
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.softmax(self.net(x), dim=1)


class EmbeddingOutput(nn.Module):
    """Wrap a PolicyNet so it outputs backbone embeddings: the backbone graph of ``hybrid`` bundles."""

    def __init__(self, net: PolicyNet):
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net.embed(x)
