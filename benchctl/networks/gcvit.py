"""Global Context Vision Transformer (GCViT, Hatamizadeh et al., ICML 2023) in plain torch.

Written from the paper: a convolutional stem to 1/4 resolution, four stages (the first
without downsampling, each later one halving the map with a Fused-MBConv downsampler), and in
every stage blocks that alternate local window self-attention with *global* window
attention, whose queries come from the whole feature map reduced to one window by a stack of
Fused-MBConv + max-pool levels (the "global query generator"); relative position bias in
every window; a LayerNorm after the last stage; average pooling and a linear head.

Departures from the reference implementations, each on purpose: the global query of each
image is used by that image's windows (``repeat_interleave``; a batch-tiling ``repeat`` pairs
windows of image b with queries of other images when the batch is larger than one), and the
network is a regressor (1 input channel, ``n_outputs`` linear outputs, no softmax).

Shapes: input (B, 1, H, W), H and W multiples of 32 with every stage map a multiple of its
window; output (B, n_outputs).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from torch import nn
from torch.nn import functional as F


@dataclass(frozen=True)
class GCViTConfig:
    """Architecture numbers. ``window_px``: window side per stage on that stage's map (px)."""

    input_px: int = 224
    in_channels: int = 1
    n_outputs: int = 209
    embed_dim: int = 64
    depths: tuple[int, ...] = (2, 2, 6, 2)
    num_heads: tuple[int, ...] = (2, 4, 8, 16)
    window_px: tuple[int, ...] = (7, 7, 14, 7)
    mlp_ratio: float = 3.0
    drop_path: float = 0.0

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> GCViTConfig:
        tuples = {k: tuple(v) for k, v in values.items() if isinstance(v, list)}
        return cls(**{**values, **tuples})

    def stage_maps(self) -> tuple[int, ...]:
        """Feature-map side of each stage (px): input/4, /8, /16, /32."""
        return tuple(self.input_px // (4 * 2**i) for i in range(len(self.depths)))

    def validate(self) -> None:
        if not (len(self.depths) == len(self.num_heads) == len(self.window_px)):
            raise ValueError("depths, num_heads and window_px need one entry per stage")
        for i, (side, window) in enumerate(zip(self.stage_maps(), self.window_px, strict=False)):
            if side < 1 or side % window:
                raise ValueError(
                    f"stage {i}: a {side} px map is not a whole number of {window} px windows "
                    f"(input {self.input_px} px)"
                )
            if side // window & (side // window - 1):
                raise ValueError(
                    f"stage {i}: map/window = {side // window} must be a power of two "
                    "(the global query generator halves the map per level)"
                )
        for i, heads in enumerate(self.num_heads):
            if (self.embed_dim * 2**i) % heads:
                raise ValueError(f"stage {i}: {self.embed_dim * 2**i} channels do not split into {heads} heads")


def xxtiny(input_px: int, n_outputs: int = 209, window_px: tuple[int, ...] | None = None) -> GCViTConfig:
    """GCViT-xxtiny (embed 64, depths 2-2-6-2, heads 2-4-8-16, MLP ratio 3: 12 M parameters at
    1000 classes). Windows default to the paper's ratios (map/8, /4, /1, /1 of stages 1-4 at 224)."""
    maps = GCViTConfig(input_px=input_px).stage_maps()
    windows = window_px or (maps[0] // 8 or 1, maps[1] // 4 or 1, maps[2], maps[3])
    return GCViTConfig(input_px=input_px, n_outputs=n_outputs, window_px=tuple(windows))


class LayerNorm2d(nn.LayerNorm):
    """LayerNorm over channels of an NCHW tensor."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.layer_norm(x.permute(0, 2, 3, 1), self.normalized_shape, self.weight, self.bias, self.eps).permute(
            0, 3, 1, 2
        )


class SqueezeExcite(nn.Module):
    def __init__(self, channels: int, ratio: float = 0.25):
        super().__init__()
        hidden = max(1, int(channels * ratio))
        self.reduce = nn.Conv2d(channels, hidden, 1)
        self.expand = nn.Conv2d(hidden, channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        gate = self.expand(F.gelu(self.reduce(x.mean(dim=(2, 3), keepdim=True))))
        return x * torch.sigmoid(gate)


class FusedMBConv(nn.Module):
    """Depth-wise 3×3 conv, GELU, squeeze-excite, point-wise conv, residual (the paper's MBConv block)."""

    def __init__(self, channels: int):
        super().__init__()
        self.dw = nn.Conv2d(channels, channels, 3, padding=1, groups=channels, bias=False)
        self.se = SqueezeExcite(channels)
        self.pw = nn.Conv2d(channels, channels, 1, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.pw(self.se(F.gelu(self.dw(x))))


class Downsample(nn.Module):
    """LayerNorm, Fused-MBConv, 3×3 stride-2 conv to ``out_channels``, LayerNorm."""

    def __init__(self, channels: int, out_channels: int):
        super().__init__()
        self.norm1 = LayerNorm2d(channels)
        self.block = FusedMBConv(channels)
        self.reduce = nn.Conv2d(channels, out_channels, 3, stride=2, padding=1, bias=False)
        self.norm2 = LayerNorm2d(out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm2(self.reduce(self.block(self.norm1(x))))


class GlobalQueryGenerator(nn.Module):
    """Feature map (B, C, S, S) → one window of global query tokens (B, w, w, C): ``levels``
    Fused-MBConv + 3×3/2 max-pool steps, S = w·2^levels (one MBConv when levels = 0)."""

    def __init__(self, channels: int, levels: int):
        super().__init__()
        layers: list[nn.Module] = []
        for i in range(max(1, levels)):
            layers.append(FusedMBConv(channels))
            if i < levels:
                layers.append(nn.MaxPool2d(3, stride=2, padding=1))
        self.layers = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(x).permute(0, 2, 3, 1)


class RelativePositionBias(nn.Module):
    def __init__(self, window: int, heads: int):
        super().__init__()
        self.table = nn.Parameter(torch.zeros((2 * window - 1) ** 2, heads))
        nn.init.trunc_normal_(self.table, std=0.02)
        coords = torch.stack(torch.meshgrid(torch.arange(window), torch.arange(window), indexing="ij")).flatten(1)
        rel = (coords[:, :, None] - coords[:, None, :]).permute(1, 2, 0) + (window - 1)
        self.register_buffer("index", rel[..., 0] * (2 * window - 1) + rel[..., 1], persistent=False)

    def forward(self) -> torch.Tensor:
        n = self.index.shape[0]
        return self.table[self.index.reshape(-1)].reshape(n, n, -1).permute(2, 0, 1)  # (heads, N, N)


class WindowAttention(nn.Module):
    """Multi-head attention inside windows; with ``global_query`` the queries are the image's
    global tokens and only keys and values come from the window."""

    def __init__(self, dim: int, heads: int, window: int, use_global: bool):
        super().__init__()
        self.heads, self.head_dim, self.use_global = heads, dim // heads, use_global
        self.scale = self.head_dim**-0.5
        self.qkv = nn.Linear(dim, dim * (2 if use_global else 3))
        self.proj = nn.Linear(dim, dim)
        self.bias = RelativePositionBias(window, heads)

    def forward(self, x: torch.Tensor, global_query: torch.Tensor | None, windows_per_image: int) -> torch.Tensor:
        bw, n, c = x.shape
        if self.use_global:
            k, v = self.qkv(x).reshape(bw, n, 2, self.heads, self.head_dim).permute(2, 0, 3, 1, 4)
            q = global_query.reshape(-1, n, self.heads, self.head_dim).permute(0, 2, 1, 3)
            q = q.repeat_interleave(windows_per_image, dim=0)
        else:
            q, k, v = self.qkv(x).reshape(bw, n, 3, self.heads, self.head_dim).permute(2, 0, 3, 1, 4)
        attn = (q * self.scale) @ k.transpose(-2, -1) + self.bias()
        out = (attn.softmax(dim=-1) @ v).transpose(1, 2).reshape(bw, n, c)
        return self.proj(out)


class DropPath(nn.Module):
    def __init__(self, p: float):
        super().__init__()
        self.p = p

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0:
            return x
        keep = torch.rand(x.shape[0], *([1] * (x.ndim - 1)), device=x.device) >= self.p
        return x * keep / (1 - self.p)


class Block(nn.Module):
    """Pre-norm transformer block on an NHWC map: (global) window attention, then an MLP."""

    def __init__(self, dim: int, heads: int, window: int, use_global: bool, mlp_ratio: float, drop_path: float):
        super().__init__()
        self.window = window
        self.norm1 = nn.LayerNorm(dim)
        self.attn = WindowAttention(dim, heads, window, use_global)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, int(dim * mlp_ratio)), nn.GELU(), nn.Linear(int(dim * mlp_ratio), dim))
        self.drop_path = DropPath(drop_path)

    def forward(self, x: torch.Tensor, global_query: torch.Tensor) -> torch.Tensor:
        b, h, w, c = x.shape
        s = self.window
        win = self.norm1(x).reshape(b, h // s, s, w // s, s, c).permute(0, 1, 3, 2, 4, 5).reshape(-1, s * s, c)
        att = self.attn(win, global_query, (h // s) * (w // s))
        att = att.reshape(b, h // s, w // s, s, s, c).permute(0, 1, 3, 2, 4, 5).reshape(b, h, w, c)
        x = x + self.drop_path(att)
        return x + self.drop_path(self.mlp(self.norm2(x)))


class Stage(nn.Module):
    def __init__(
        self,
        dim: int,
        depth: int,
        heads: int,
        window: int,
        map_px: int,
        downsample: bool,
        mlp_ratio: float,
        drop_paths: list[float],
        final_norm: bool,
    ):
        super().__init__()
        self.downsample = Downsample(dim // 2, dim) if downsample else nn.Identity()
        self.global_query = GlobalQueryGenerator(dim, int(math.log2(map_px // window)))
        self.blocks = nn.ModuleList(
            Block(dim, heads, window, i % 2 == 1, mlp_ratio, drop_paths[i]) for i in range(depth)
        )
        self.norm = nn.LayerNorm(dim) if final_norm else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.downsample(x)
        query = self.global_query(x)
        x = x.permute(0, 2, 3, 1)
        for block in self.blocks:
            x = block(x, query)
        return self.norm(x).permute(0, 3, 1, 2)


class GCViT(nn.Module):
    """GCViT regressor: (B, in_channels, input_px, input_px) → (B, n_outputs)."""

    def __init__(self, config: GCViTConfig):
        super().__init__()
        config.validate()
        self.config = config
        dim = config.embed_dim
        self.stem = nn.Sequential(nn.Conv2d(config.in_channels, dim, 3, stride=2, padding=1), Downsample(dim, dim))
        rates = torch.linspace(0, config.drop_path, sum(config.depths)).tolist()
        stages, start = [], 0
        for i, (depth, heads, window, side) in enumerate(
            zip(config.depths, config.num_heads, config.window_px, config.stage_maps(), strict=False)
        ):
            stages.append(
                Stage(
                    dim * 2**i,
                    depth,
                    heads,
                    window,
                    side,
                    i > 0,
                    config.mlp_ratio,
                    rates[start : start + depth],
                    i == len(config.depths) - 1,
                )
            )
            start += depth
        self.stages = nn.Sequential(*stages)
        self.head = nn.Linear(dim * 2 ** (len(config.depths) - 1), config.n_outputs)
        self.apply(_init_weights)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.stages(self.stem(x)).mean(dim=(2, 3)))


def _init_weights(module: nn.Module) -> None:
    if isinstance(module, nn.Linear):
        nn.init.trunc_normal_(module.weight, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)


def parameter_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
