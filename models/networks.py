"""Building blocks of the DreamerV3-style world model: conv encoder/decoder, MLPs, LayerNorm GRU."""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F


def symlog(x: torch.Tensor) -> torch.Tensor:
    return torch.sign(x) * torch.log1p(x.abs())


class ChannelNorm(nn.Module):
    """LayerNorm over the channel axis of an NCHW map (DreamerV3 normalises conv channels)."""

    def __init__(self, channels: int):
        super().__init__()
        self.norm = nn.LayerNorm(channels, eps=1e-3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)


def mlp(inp: int, hidden: int, layers: int, out: int | None = None) -> nn.Sequential:
    """`layers` x (Linear, LayerNorm, SiLU), then an optional linear head."""
    mods: list[nn.Module] = []
    for i in range(layers):
        mods += [nn.Linear(inp if i == 0 else hidden, hidden, bias=False), nn.LayerNorm(hidden, eps=1e-3), nn.SiLU()]
    if out is not None:
        mods.append(nn.Linear(hidden if layers else inp, out))
    return nn.Sequential(*mods)


class ConvEncoder(nn.Module):
    """Stride-2 k4 convs, depth doubling each stage: 64x64 -> 4x4 (four stages)."""

    def __init__(self, in_channels: int, depth: int, stages: int = 4, image_size: int = 64):
        super().__init__()
        layers: list[nn.Module] = []
        ch = in_channels
        for i in range(stages):
            out = depth * 2**i
            layers += [nn.Conv2d(ch, out, 4, 2, 1, bias=False), ChannelNorm(out), nn.SiLU()]
            ch = out
        self.net = nn.Sequential(*layers)
        self.out_channels = ch
        self.out_size = image_size // 2**stages
        self.out_dim = ch * self.out_size**2

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [B, C, H, W] in [-0.5, 0.5]
        return self.net(x).flatten(1)


class ConvDecoder(nn.Module):
    """Mirror of the encoder: features -> 4x4 map -> transposed convs -> image (minus 0.5)."""

    def __init__(self, feat_dim: int, out_channels: int, depth: int, stages: int = 4, image_size: int = 64):
        super().__init__()
        self.start_channels = depth * 2 ** (stages - 1)
        self.start_size = image_size // 2**stages
        self.proj = nn.Linear(feat_dim, self.start_channels * self.start_size**2)
        layers: list[nn.Module] = []
        ch = self.start_channels
        for i in reversed(range(stages - 1)):
            out = depth * 2**i
            layers += [nn.ConvTranspose2d(ch, out, 4, 2, 1, bias=False), ChannelNorm(out), nn.SiLU()]
            ch = out
        layers.append(nn.ConvTranspose2d(ch, out_channels, 4, 2, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        x = self.proj(feat).view(-1, self.start_channels, self.start_size, self.start_size)
        return self.net(x)


class LayerNormGRUCell(nn.Module):
    """DreamerV3's GRU: one linear over [input, state], LayerNorm, update gate biased towards keeping h."""

    def __init__(self, inp: int, hidden: int):
        super().__init__()
        self.linear = nn.Linear(inp + hidden, 3 * hidden, bias=False)
        self.norm = nn.LayerNorm(3 * hidden, eps=1e-3)

    def forward(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        reset, cand, update = self.norm(self.linear(torch.cat([x, h], -1))).chunk(3, -1)
        reset = torch.sigmoid(reset)
        cand = torch.tanh(reset * cand)
        update = torch.sigmoid(update - 1)
        return update * cand + (1 - update) * h


def images_to_input(images: torch.Tensor) -> torch.Tensor:
    """uint8 [..., H, W, C] -> float [..., C, H, W] in [-0.5, 0.5]."""
    return images.movedim(-1, -3).float() / 255.0 - 0.5


def kl_free_bits(post: torch.distributions.Distribution, prior: torch.distributions.Distribution,
                 free: float) -> torch.Tensor:
    return F.relu(torch.distributions.kl_divergence(post, prior) - free) + free
