"""Which network runs which denoising step (as DPPO makes explicit), and the log-probs PPO needs of them.

`model` is the fine-tuned copy of a `Denoiser` (an SODPPlanner, or a LeRobot DiffusionPolicy's model through
`finetune/lerobot_diffusion.py`): anything with `encode(obs)`, `eps(x, t, cond)`, `eps_batched(x, t, cond)`,
`loss(obs, chunks)`, `schedule` and `chunk_shape`; `sampler` says how its chain is sampled; `frozen` is the
pre-trained planner, never updated. With `ft_denoising_steps = K'`, the first S - K' steps of the S-step
chain run `frozen` and only the last K' run (and are optimised in) the fine-tuned copy. `frozen` is also the
reference of the `kl` regulariser. `log_prob_mask` (H, 1) keeps only some steps of the chunk in the
log-probs (the fine-tuner's default: the executed ones, the only ones the reward is evidence about).
`noise_clip` and `log_prob_clamp` are DPPO's guards (`diffusion.sample`); `precision` is the update's
denoiser precision (`finetune/precision.py`).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Protocol

import torch
from torch import Tensor, nn

from lerobot_sodp import diffusion
from lerobot_sodp.diffusion import NoiseSchedule
from lerobot_sodp.finetune.precision import autocast


class Denoiser(Protocol):
    """What the chain needs of a conditional diffusion model over action chunks (normalised actions)."""

    schedule: NoiseSchedule

    @property
    def chunk_shape(self) -> tuple[int, int]: ...

    def encode(self, obs: dict[str, Tensor]) -> Tensor: ...

    def eps(self, sample: Tensor, t: int, cond: Tensor) -> Tensor: ...

    def eps_batched(self, sample: Tensor, t: Tensor, cond: Tensor) -> Tensor: ...

    def loss(self, obs: dict[str, Tensor], chunks: Tensor) -> Tensor: ...


@dataclass(frozen=True)
class ChainSampler:
    """The stochastic sampler of the fine-tuned chain: `num_steps` reverse steps of the schedule, each a
    Gaussian of std max(eta * the step's posterior std, min_std) (DPPO's floor), and the chunk rows that
    run in the env (`executed`)."""

    num_steps: int
    eta: float
    min_std: float
    executed: slice

    @classmethod
    def of_sodp(cls, config) -> ChainSampler:
        """An SODP planner's own chain settings (--policy.num_inference_steps, chain_eta, chain_min_std)."""
        return cls(config.num_inference_steps, config.chain_eta, config.chain_min_std, config.executed_slice)


class FineTunedChain:
    def __init__(
        self,
        model: nn.Module,
        ft_denoising_steps: int | None = None,
        frozen: nn.Module | None = None,
        log_prob_mask: Tensor | None = None,
        noise_clip: float | None = None,
        log_prob_clamp: tuple[float | None, float | None] | None = None,
        precision: str = "fp32",
        sampler: ChainSampler | None = None,
    ):
        """`sampler` None: the SODP planner's own (`ChainSampler.of_sodp(model.config)`)."""
        self.model = model
        self.sampler = sampler if sampler is not None else ChainSampler.of_sodp(model.config)
        self.log_prob_mask = log_prob_mask
        self.noise_clip = noise_clip
        self.log_prob_clamp = log_prob_clamp
        self.precision = precision
        self.num_steps = self.sampler.num_steps
        k_ft = self.num_steps if ft_denoising_steps is None else ft_denoising_steps
        if not 1 <= k_ft <= self.num_steps:
            raise ValueError(
                f"ft_denoising_steps must be in [1, num_inference_steps={self.num_steps}], "
                f"got {ft_denoising_steps}"
            )
        # Step indices of the chain (0 = the noisiest step a^K -> a^{K-1}) that the fine-tuned copy runs.
        self.ft_indices = list(range(self.num_steps - k_ft, self.num_steps))
        self.frozen = (frozen if frozen is not None else copy.deepcopy(model)).requires_grad_(False).eval()
        pairs = model.schedule.step_pairs(self.num_steps)
        device = next(model.parameters()).device
        # (t, t_prev) of each fine-tuned step by its position 0..K'-1 (the storage's log-prob column).
        self.step_t = torch.tensor([pairs[i][0] for i in self.ft_indices], device=device)
        self.step_t_prev = torch.tensor([pairs[i][1] for i in self.ft_indices], device=device)

    @property
    def n_frozen_steps(self) -> int:
        return self.num_steps - len(self.ft_indices)

    @property
    def device(self) -> torch.device:
        return self.step_t.device

    def autocast(self):
        return autocast(self.device, self.precision)

    @torch.no_grad()
    def sample(self, obs: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """Stochastic chains (B, S+1, H, A) and old log-probs at the fine-tuned steps (B, K'), in fp32: at a
        rollout's few envs per call bf16 is slower than fp32 on a CPU (its casts cost more than its matmuls
        save), and its rounding against the update's is measured
        (docs/decisions/0002-fine-tune-precision.md)."""
        cond = self.model.encode(obs)
        eps = self.model.eps
        if self.n_frozen_steps > 0:
            frozen_cond = self.frozen.encode(obs)
            frozen_timesteps = set(self.model.schedule.timesteps(self.num_steps)[: self.n_frozen_steps])

            def eps(x: Tensor, t: int, _cond: Tensor) -> Tensor:
                if t in frozen_timesteps:
                    return self.frozen.eps(x, t, frozen_cond)
                return self.model.eps(x, t, cond)

        out = diffusion.sample(
            eps,
            cond,
            self.model.schedule,
            shape=self.model.chunk_shape,
            num_steps=self.num_steps,
            eta=self.sampler.eta,
            min_std=self.sampler.min_std,
            record_chain=True,
            log_prob_mask=self.log_prob_mask,
            noise_clip=self.noise_clip,
            log_prob_clamp=self.log_prob_clamp,
        )
        return out.chain, out.log_probs[:, self.ft_indices]

    def log_probs(self, obs: dict[str, Tensor], chain: Tensor) -> Tensor:
        """log pi_theta at the fine-tuned steps (B, K') of whole chains, one denoiser call per step (with
        grad; the reference that `pair_log_probs` equals)."""
        with self.autocast():
            return diffusion.chain_log_probs(
                self.model.eps, self.model.encode(obs), chain, self.model.schedule, self.num_steps,
                self.sampler.eta, self.sampler.min_std, step_indices=self.ft_indices,
                log_prob_mask=self.log_prob_mask, log_prob_clamp=self.log_prob_clamp,
            )  # fmt: skip

    def pair_log_probs(self, obs: dict[str, Tensor], x_t: Tensor, x_next: Tensor, step: Tensor) -> Tensor:
        """log pi_theta (B,) of B (state, fine-tuned step) pairs in one denoiser call (with grad): pair b is
        the step at position step[b] (0..K'-1) from x_t[b] to x_next[b], observed obs[b]."""
        step = step.to(self.device)
        with self.autocast():
            return diffusion.pair_log_probs(
                self.model.eps_batched, self.model.encode(obs), x_t, x_next, self.step_t[step],
                self.step_t_prev[step], self.model.schedule, self.sampler.eta, self.sampler.min_std,
                log_prob_mask=self.log_prob_mask, log_prob_clamp=self.log_prob_clamp,
            )  # fmt: skip

    @property
    def log_prob_dims(self) -> int:
        """How many action dims each step's log-prob sums over (for the per-dimension mean ratio)."""
        horizon, action_dim = self.model.chunk_shape
        rows = horizon if self.log_prob_mask is None else int(self.log_prob_mask.sum().item())
        return rows * action_dim
