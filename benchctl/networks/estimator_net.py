"""A network as an estimator: input standardisation and output scale around a backbone.

``EstimatorNet(x)``: x (B, 1, P, P) network input (``optics.signals.network_frame`` padded to
P) → (B, n_modes) modal coefficients, rad rms at the WFS wavelength. The standardisation
(per-pixel mean, one global std) and the per-mode output scale are buffers, so they travel
inside the checkpoint with the weights.
"""

from __future__ import annotations

import torch
from torch import nn

from benchctl.networks.cnn import ResNet, ResNetConfig
from benchctl.networks.gcvit import GCViT, GCViTConfig, xxtiny

ARCHITECTURES = ("gcvit-xxtiny", "gcvit-narrow", "resnet")


def architecture_config(name: str, input_px: int, n_outputs: int) -> dict:
    """Architecture numbers by name: ``gcvit-xxtiny`` (the paper's), ``gcvit-narrow`` (half
    its width: embed 32, heads 1-2-4-8, a quarter of its FLOPs) and the ``resnet`` baseline."""
    if name == "gcvit-xxtiny":
        return xxtiny(input_px, n_outputs).to_dict()
    if name == "gcvit-narrow":
        base = xxtiny(input_px, n_outputs)
        return GCViTConfig(**{**base.to_dict(), "embed_dim": 32, "num_heads": (1, 2, 4, 8)}).to_dict()
    if name == "resnet":
        return ResNetConfig(input_px=input_px, n_outputs=n_outputs).to_dict()
    raise ValueError(f"unknown architecture {name!r}; choose one of {', '.join(ARCHITECTURES)}")


def build_backbone(name: str, config: dict) -> nn.Module:
    if name.startswith("gcvit"):
        return GCViT(GCViTConfig.from_dict(config))
    if name == "resnet":
        return ResNet(ResNetConfig.from_dict(config))
    raise ValueError(f"unknown architecture {name!r}; choose one of {', '.join(ARCHITECTURES)}")


class EstimatorNet(nn.Module):
    def __init__(self, architecture: str, config: dict):
        super().__init__()
        self.architecture, self.config = architecture, config
        self.backbone = build_backbone(architecture, config)
        p, n = config["input_px"], config["n_outputs"]
        self.register_buffer("input_mean", torch.zeros(1, 1, p, p))
        self.register_buffer("input_std", torch.ones(()))
        self.register_buffer("output_scale", torch.ones(n))

    @torch.no_grad()
    def set_standardisation(self, inputs: torch.Tensor, labels: torch.Tensor) -> None:
        """From a representative batch: per-pixel input mean, global input std, per-mode label rms."""
        self.input_mean.copy_(inputs.mean(dim=0, keepdim=True))
        self.input_std.copy_((inputs - self.input_mean).std().clamp_min(1e-12))
        self.output_scale.copy_(labels.pow(2).mean(dim=0).sqrt().clamp_min(1e-6))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.backbone((x - self.input_mean) / self.input_std) * self.output_scale
