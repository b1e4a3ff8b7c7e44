"""Residual MLP denoiser over the flattened action chunk: cheaper than the UNet for short chunks."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from lerobot_sodp.nets.unet1d import embed_timesteps, time_mlp


class ResidualBlock(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.net = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, dim), nn.Mish(), nn.Linear(dim, dim))

    def forward(self, x: Tensor) -> Tensor:
        return x + self.net(x)


class MLPDenoiser(nn.Module):
    """eps_theta(a^k, k, c): (B, H, A), (B,), (B, C) -> (B, H, A)."""

    def __init__(
        self,
        action_dim: int,
        horizon: int,
        global_cond_dim: int,
        hidden_dim: int = 512,
        n_layers: int = 4,
        time_embed_dim: int = 128,
    ):
        super().__init__()
        self.horizon, self.action_dim = horizon, action_dim
        self.time_embed = time_mlp(time_embed_dim)
        self.inp = nn.Linear(horizon * action_dim + time_embed_dim + global_cond_dim, hidden_dim)
        self.blocks = nn.Sequential(*[ResidualBlock(hidden_dim) for _ in range(n_layers)])
        self.out = nn.Sequential(nn.LayerNorm(hidden_dim), nn.Linear(hidden_dim, horizon * action_dim))

    def forward(self, sample: Tensor, timestep: Tensor, global_cond: Tensor) -> Tensor:
        x = torch.cat([sample.flatten(1), embed_timesteps(self.time_embed, timestep), global_cond], dim=-1)
        return self.out(self.blocks(self.inp(x))).view(-1, self.horizon, self.action_dim)
