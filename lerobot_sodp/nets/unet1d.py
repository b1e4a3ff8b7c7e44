"""FiLM-conditioned 1-D temporal UNet over an action chunk (the Diffusion Policy / DP3 denoiser)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn


class SinusoidalTimeEmbedding(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        half = dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / max(half - 1, 1))
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, t: Tensor) -> Tensor:
        args = t.float()[:, None] * self.freqs[None, :]
        return torch.cat([args.sin(), args.cos()], dim=-1)


def time_mlp(embed_dim: int) -> nn.Sequential:
    return nn.Sequential(
        SinusoidalTimeEmbedding(embed_dim),
        nn.Linear(embed_dim, embed_dim * 4),
        nn.Mish(),
        nn.Linear(embed_dim * 4, embed_dim),
    )


def embed_timesteps(time_embed: nn.Module, timestep: Tensor) -> Tensor:
    """time_embed(timestep) (B,) -> (B, D), run once per distinct timestep: a sampler's batch shares one, a
    fine-tune minibatch holds a few, so the embedding MLP's cost no longer grows with the batch."""
    distinct, inverse = torch.unique(timestep, return_inverse=True)
    return time_embed(distinct)[inverse]


class Conv1dBlock(nn.Sequential):
    def __init__(self, in_ch: int, out_ch: int, kernel_size: int, n_groups: int):
        super().__init__(
            nn.Conv1d(in_ch, out_ch, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, out_ch),
            nn.Mish(),
        )


class FiLMResidualBlock(nn.Module):
    """Two conv blocks; the condition sets a per-channel bias (and scale) between them."""

    def __init__(
        self, in_ch: int, out_ch: int, cond_dim: int, kernel_size: int, n_groups: int, film_scale: bool
    ):
        super().__init__()
        self.block1 = Conv1dBlock(in_ch, out_ch, kernel_size, n_groups)
        self.block2 = Conv1dBlock(out_ch, out_ch, kernel_size, n_groups)
        self.film_scale = film_scale
        self.out_ch = out_ch
        self.cond = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, out_ch * (2 if film_scale else 1)))
        self.residual = nn.Conv1d(in_ch, out_ch, 1) if in_ch != out_ch else nn.Identity()

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        h = self.block1(x)
        film = self.cond(cond).unsqueeze(-1)
        if self.film_scale:
            scale, bias = film[:, : self.out_ch], film[:, self.out_ch :]
            h = scale * h + bias
        else:
            h = h + film
        return self.block2(h) + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """eps_theta(a^k, k, c): (B, H, A), (B,), (B, C) -> (B, H, A). Downsamples len(down_dims) - 1 times."""

    def __init__(
        self,
        action_dim: int,
        global_cond_dim: int,
        down_dims: Sequence[int] = (128, 256, 384),
        kernel_size: int = 5,
        n_groups: int = 8,
        time_embed_dim: int = 128,
        film_scale: bool = True,
    ):
        super().__init__()
        self.time_embed = time_mlp(time_embed_dim)
        cond_dim = time_embed_dim + global_cond_dim
        chans = [action_dim, *down_dims]
        pairs = list(zip(chans[:-1], chans[1:]))

        def block(i: int, o: int) -> FiLMResidualBlock:
            return FiLMResidualBlock(i, o, cond_dim, kernel_size, n_groups, film_scale)

        self.down = nn.ModuleList()
        for idx, (c_in, c_out) in enumerate(pairs):
            last = idx == len(pairs) - 1
            sample = nn.Identity() if last else nn.Conv1d(c_out, c_out, 3, stride=2, padding=1)
            self.down.append(nn.ModuleList([block(c_in, c_out), block(c_out, c_out), sample]))
        mid = down_dims[-1]
        self.mid = nn.ModuleList([block(mid, mid), block(mid, mid)])
        self.up = nn.ModuleList()
        for c_in, c_out in reversed(pairs[1:]):
            self.up.append(
                nn.ModuleList(
                    [block(c_out * 2, c_in), block(c_in, c_in), nn.ConvTranspose1d(c_in, c_in, 4, 2, 1)]
                )
            )
        self.final = nn.Sequential(
            Conv1dBlock(down_dims[0], down_dims[0], kernel_size, n_groups),
            nn.Conv1d(down_dims[0], action_dim, 1),
        )

    def forward(self, sample: Tensor, timestep: Tensor, global_cond: Tensor) -> Tensor:
        x = sample.transpose(1, 2)
        cond = torch.cat([embed_timesteps(self.time_embed, timestep), global_cond], dim=-1)
        skips = []
        for res1, res2, downsample in self.down:
            x = res2(res1(x, cond), cond)
            skips.append(x)
            x = downsample(x)
        for res in self.mid:
            x = res(x, cond)
        for res1, res2, upsample in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = upsample(res2(res1(x, cond), cond))
        return self.final(x).transpose(1, 2)
