"""One iteration's on-policy data, and the view of it that the update draws minibatches from.

The update's unit is a (chunk, fine-tuned denoising step) pair: pair p is flattened chunk p // K' at
fine-tuned step p % K'. `RolloutPairs` gathers a minibatch of pairs from the stored chains without
materialising all of them.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass
class RolloutStorage:
    """One iteration's on-policy data, allocated once. T = n_steps chunks per env, N = n_envs,
    S = chain steps."""

    obs: dict[str, Tensor]  # obs[k][T, N, T_o, ...] normalised observation windows
    chains: Tensor  # [T, N, S+1, H, A] denoising chains, chains[:, :, 0] = a^K, chains[:, :, -1] = a^0
    log_probs: Tensor  # [T, N, K'] old log-probs at the fine-tuned denoising steps
    rewards: Tensor  # [T, N] chunk reward: sum of env rewards over the executed steps
    terminated: Tensor  # [T, N] the episode truly ended during this chunk (the return stops)
    truncated: Tensor  # [T, N] the episode hit its time limit during this chunk (the return goes on)
    chunk_success: Tensor  # [T, N] some step of this chunk succeeded
    env_steps: Tensor  # [T, N] env steps executed by this chunk (< n_action_steps at episode ends)
    next_obs: dict[str, Tensor]  # next_obs[k][N, T_o, ...] windows after the last chunk (critic bootstrap)
    final_obs: dict[str, Tensor]  # final_obs[k][T, N, T_o, ...] the window a truncated episode ended on

    @classmethod
    def allocate(
        cls, n_steps: int, n_envs: int, obs_shapes: dict[str, tuple], chain_shape: tuple, n_ft_steps: int
    ) -> RolloutStorage:
        return cls(
            obs={k: torch.zeros((n_steps, n_envs, *s)) for k, s in obs_shapes.items()},
            chains=torch.zeros((n_steps, n_envs, *chain_shape)),
            log_probs=torch.zeros((n_steps, n_envs, n_ft_steps)),
            rewards=torch.zeros((n_steps, n_envs)),
            terminated=torch.zeros((n_steps, n_envs), dtype=torch.bool),
            truncated=torch.zeros((n_steps, n_envs), dtype=torch.bool),
            chunk_success=torch.zeros((n_steps, n_envs), dtype=torch.bool),
            env_steps=torch.zeros((n_steps, n_envs), dtype=torch.long),
            next_obs={k: torch.zeros((n_envs, *s)) for k, s in obs_shapes.items()},
            final_obs={k: torch.zeros((n_steps, n_envs, *s)) for k, s in obs_shapes.items()},
        )

    @property
    def n_steps(self) -> int:
        return self.rewards.shape[0]

    @property
    def dones(self) -> Tensor:
        """[T, N] the episode ended during this chunk, either way."""
        return self.terminated | self.truncated


@dataclass
class PairBatch:
    """A minibatch of pairs: `chunk` / `step` (B,) the flattened chunk and the fine-tuned step (0..K'-1),
    `obs` (each key (B, T_o, ...)), `x_t` / `x_next` (B, H, A) the step's start and end, `old_log_probs`
    (B,) their log-probs at the rollout."""

    chunk: Tensor
    step: Tensor
    obs: dict[str, Tensor]
    x_t: Tensor
    x_next: Tensor
    old_log_probs: Tensor


class RolloutPairs:
    """The rollout's chunks flattened over (T, N), indexed by pair."""

    def __init__(self, storage: RolloutStorage, ft_indices: list[int]):
        self.obs = {k: v.flatten(0, 1) for k, v in storage.obs.items()}
        self.chains = storage.chains.flatten(0, 1)
        self.old_log_probs = storage.log_probs.flatten(0, 1)
        self.n_chunks, self.n_steps = self.old_log_probs.shape
        self.chain_index = torch.tensor(ft_indices)  # the chain state each fine-tuned step starts from

    def __len__(self) -> int:
        return self.n_chunks * self.n_steps

    def gather(self, pairs: Tensor, device: torch.device | str = "cpu") -> PairBatch:
        chunk, step = pairs // self.n_steps, pairs % self.n_steps
        index = self.chain_index[step]
        return PairBatch(
            chunk=chunk,
            step=step,
            obs={k: v[chunk].to(device) for k, v in self.obs.items()},
            x_t=self.chains[chunk, index].to(device),
            x_next=self.chains[chunk, index + 1].to(device),
            old_log_probs=self.old_log_probs[chunk, step].to(device),
        )

    def all(self) -> PairBatch:
        """Every pair, in pair order."""
        return self.gather(torch.arange(len(self)))
