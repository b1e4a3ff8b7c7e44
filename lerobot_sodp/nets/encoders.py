"""Observation encoders: a state MLP and the DP3-style point-cloud encoder (docs/method.md §2)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn


def _mlp(in_dim: int, dims: Sequence[int], norm: bool) -> nn.Sequential:
    layers: list[nn.Module] = []
    for out_dim in dims:
        layers.append(nn.Linear(in_dim, out_dim))
        if norm:
            layers.append(nn.LayerNorm(out_dim))
        layers.append(nn.ReLU())
        in_dim = out_dim
    return nn.Sequential(*layers)


class StateEncoder(nn.Module):
    """S -> 64 -> 64 (ReLU between, none after the last layer) as in DP3's state branch."""

    def __init__(self, in_dim: int, dims: Sequence[int] = (64, 64)):
        super().__init__()
        if not dims:
            raise ValueError("StateEncoder needs at least one layer width.")
        hidden = _mlp(in_dim, dims[:-1], norm=False)
        self.net = nn.Sequential(*hidden, nn.Linear(([in_dim, *dims])[-2], dims[-1]))
        self.out_dim = dims[-1]

    def forward(self, state: Tensor) -> Tensor:
        return self.net(state)


class PointCloudEncoder(nn.Module):
    """DP3's encoder: shared per-point MLP with LayerNorm+ReLU, max-pool over points, Linear + LayerNorm.

    Max-pooling makes the code invariant to point order, which farthest-point sampling does not fix.
    """

    def __init__(self, in_dim: int = 3, dims: Sequence[int] = (64, 128, 256), out_dim: int = 64):
        super().__init__()
        self.in_dim = in_dim
        self.point_mlp = _mlp(in_dim, dims, norm=True)
        self.project = nn.Sequential(nn.Linear(dims[-1], out_dim), nn.LayerNorm(out_dim))
        self.out_dim = out_dim

    def forward(self, points: Tensor) -> Tensor:
        """points: (B, N, in_dim) -> (B, out_dim)."""
        if points.shape[-1] != self.in_dim:
            raise ValueError(
                f"PointCloudEncoder expects (B, N, {self.in_dim}) points, got {tuple(points.shape)}"
            )
        feats = self.point_mlp(points)
        return self.project(torch.amax(feats, dim=-2))
