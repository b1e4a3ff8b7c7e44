"""The planner network: observation encoders + denoiser. Plain torch, no LeRobot batch conventions.

`encode(obs)` turns the last T_o observations into the global condition; `eps(a_k, t, cond)` predicts the
noise. The fine-tuner calls both directly.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from lerobot_sodp.nets.encoders import PointCloudEncoder, StateEncoder
from lerobot_sodp.nets.mlp_denoiser import MLPDenoiser
from lerobot_sodp.nets.unet1d import ConditionalUnet1D


class SODPNetwork(nn.Module):
    def __init__(
        self,
        *,
        state_dims: dict[str, int],
        action_dim: int,
        horizon: int,
        n_obs_steps: int,
        pointcloud_dim: int | None = None,
        denoiser: str = "unet",
        state_encoder_dims: tuple[int, ...] = (64, 64),
        pointcloud_encoder_dims: tuple[int, ...] = (64, 128, 256),
        pointcloud_out_dim: int = 64,
        down_dims: tuple[int, ...] = (128, 256, 384),
        kernel_size: int = 5,
        n_groups: int = 8,
        time_embed_dim: int = 128,
        film_scale: bool = True,
        mlp_hidden_dim: int = 512,
        mlp_n_layers: int = 4,
    ):
        super().__init__()
        self.state_keys = list(state_dims)
        self.action_dim, self.horizon, self.n_obs_steps = action_dim, horizon, n_obs_steps
        # One encoder per vector input, keyed by position (module names cannot hold dots).
        self.state_encoders = nn.ModuleList(
            [StateEncoder(dim, state_encoder_dims) for dim in state_dims.values()]
        )
        self.pointcloud_encoder = (
            PointCloudEncoder(pointcloud_dim, pointcloud_encoder_dims, pointcloud_out_dim)
            if pointcloud_dim is not None
            else None
        )
        per_step = sum(e.out_dim for e in self.state_encoders)
        per_step += self.pointcloud_encoder.out_dim if self.pointcloud_encoder is not None else 0
        self.cond_dim = per_step * n_obs_steps
        if denoiser == "unet":
            self.denoiser = ConditionalUnet1D(
                action_dim, self.cond_dim, down_dims, kernel_size, n_groups, time_embed_dim, film_scale
            )
        elif denoiser == "mlp":
            self.denoiser = MLPDenoiser(
                action_dim, horizon, self.cond_dim, mlp_hidden_dim, mlp_n_layers, time_embed_dim
            )
        else:
            raise ValueError(f"denoiser must be 'unet' or 'mlp', got '{denoiser}'")

    def encode(self, states: dict[str, Tensor], pointcloud: Tensor | None = None) -> Tensor:
        """states[k]: (B, T_o, S_k); pointcloud: (B, T_o, N, D) -> global condition (B, T_o * per_step)."""
        parts = [enc(states[key]) for key, enc in zip(self.state_keys, self.state_encoders)]
        if self.pointcloud_encoder is not None:
            if pointcloud is None:
                raise ValueError("this planner was built with a point-cloud encoder; pass the point cloud")
            b, t = pointcloud.shape[:2]
            parts.append(self.pointcloud_encoder(pointcloud.flatten(0, 1)).view(b, t, -1))
        return torch.cat(parts, dim=-1).flatten(1)

    def eps(self, sample: Tensor, t: int, cond: Tensor) -> Tensor:
        """Per-step denoiser call for the sampler: one timestep for the whole batch."""
        return self.denoiser(
            sample, torch.full((sample.shape[0],), t, device=sample.device, dtype=torch.long), cond
        )

    def eps_batched(self, sample: Tensor, t: Tensor, cond: Tensor) -> Tensor:
        return self.denoiser(sample, t, cond)
