"""Noise schedule, pre-training loss and the stochastic DDIM reverse step with its Gaussian log-probability.

Pre-training, inference and RL fine-tuning all call these functions, so the probability that the fine-tuner
optimises is exactly the one the policy samples from (docs/method.md §2-3). A denoiser is any callable
`eps_fn(a_k: (B, H, A), t: int, cond: (B, C)) -> (B, H, A)`; `t` is a training timestep in [0, K).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

EpsFn = Callable[[Tensor, int, Tensor], Tensor]

_LOG_2PI = math.log(2.0 * math.pi)


POSTERIORS = ("ddim", "ddpm")


class NoiseSchedule:
    """abar_k of a DDPM schedule (computed by diffusers, the well-kept reference), DDIM step spacing, and the
    reverse step's family: `ddim` (Song et al.'s step, stochasticity eta) or `ddpm` (the DDPM posterior
    q(a^{t_prev} | a^t, a^0) at the predicted a^0, as diffusers' DDPMScheduler steps; eta scales its std,
    1 = the scheduler's own)."""

    def __init__(
        self,
        num_train_timesteps: int = 100,
        beta_schedule: str = "squaredcos_cap_v2",
        beta_start: float = 0.0001,
        beta_end: float = 0.02,
        clip_sample: bool = True,
        clip_sample_range: float = 1.0,
        posterior: str = "ddim",
        alphas_cumprod: Tensor | None = None,
    ):
        if posterior not in POSTERIORS:
            raise ValueError(f"posterior must be one of {POSTERIORS}, got '{posterior}'")
        if alphas_cumprod is None:
            from diffusers import DDPMScheduler

            alphas_cumprod = DDPMScheduler(
                num_train_timesteps=num_train_timesteps,
                beta_schedule=beta_schedule,
                beta_start=beta_start,
                beta_end=beta_end,
            ).alphas_cumprod
        self.num_train_timesteps = len(alphas_cumprod)
        self.alphas_cumprod = alphas_cumprod.detach().to("cpu", torch.float32).clone()
        self.clip_sample = clip_sample
        self.clip_sample_range = clip_sample_range
        self.posterior = posterior

    @classmethod
    def from_config(cls, config) -> NoiseSchedule:
        return cls(
            num_train_timesteps=config.num_train_timesteps,
            beta_schedule=config.beta_schedule,
            beta_start=config.beta_start,
            beta_end=config.beta_end,
            clip_sample=config.clip_sample,
            clip_sample_range=config.clip_sample_range,
        )

    def abar(self, t: int) -> float:
        """abar_t; t = -1 is the clean end of the chain (abar = 1)."""
        return 1.0 if t < 0 else float(self.alphas_cumprod[t])

    def timesteps(self, num_steps: int) -> list[int]:
        """DDIM's evenly spaced training timesteps, noisiest first (e.g. K=100, 10 steps: 90, 80, ..., 0)."""
        if not 1 <= num_steps <= self.num_train_timesteps:
            raise ValueError(f"num_steps must be in [1, {self.num_train_timesteps}], got {num_steps}")
        ratio = self.num_train_timesteps // num_steps
        return [i * ratio for i in reversed(range(num_steps))]

    def step_pairs(self, num_steps: int) -> list[tuple[int, int]]:
        """(t, t_prev) of each reverse step, noisiest first; t_prev = -1 is the clean end. The one walk over
        the chain that sampling, log-probs and the KL regulariser all take."""
        steps = self.timesteps(num_steps)
        return list(zip(steps, [*steps[1:], -1], strict=True))

    def step_distribution(
        self, eps: Tensor, x_t: Tensor, t: int, t_prev: int, eta: float, min_std: float
    ) -> tuple[Tensor, float]:
        """Mean and std of pi(a^{t_prev} | a^t, s): the DDIM reverse step with stochasticity eta (Song et
        al. 2021, eq. 12 for the mean, eq. 16 for sigma), or the DDPM posterior (`posterior="ddpm"`), its
        std floored at min_std. The one step that sampling, the chain's log-probs and the KL regulariser
        share, as diffusers' schedulers keep one `step()`."""
        abar_t, abar_prev = self.abar(t), self.abar(t_prev)
        eps = eps.float()  # a bf16 denoiser's output: the step itself is computed in fp32
        x0 = (x_t - math.sqrt(1.0 - abar_t) * eps) / math.sqrt(abar_t)  # eq. 12, "predicted x_0"
        if self.clip_sample:
            x0 = x0.clamp(-self.clip_sample_range, self.clip_sample_range)
        variance = (1.0 - abar_prev) / (1.0 - abar_t) * (1.0 - abar_t / abar_prev)  # eq. 16 / eta^2
        sigma = eta * math.sqrt(max(variance, 0.0))
        x0_coeff, other_coeff = self._mean_coefficients(abar_t, abar_prev, sigma)
        other = x_t if self.posterior == "ddpm" else eps
        return x0_coeff * x0 + other_coeff * other, max(sigma, min_std)

    def _mean_coefficients(self, abar_t, abar_prev, sigma) -> tuple:
        """The step's mean is x0_coeff * x_0 + other_coeff * (eps for DDIM, x_t for DDPM): numbers for one
        step, float64 tensors for a batch of pairs (each rounded to fp32 once, as the numbers are)."""
        if self.posterior == "ddpm":  # Ho et al. 2020, eq. 7, as diffusers' DDPMScheduler.step
            beta = 1.0 - abar_t / abar_prev
            x0_coeff = abar_prev**0.5 * beta / (1.0 - abar_t)
            return x0_coeff, (abar_t / abar_prev) ** 0.5 * (1.0 - abar_prev) / (1.0 - abar_t)
        rest = 1.0 - abar_prev - sigma**2  # eq. 12, "direction to x_t"
        rest = rest.clamp(min=0.0) if isinstance(rest, Tensor) else max(rest, 0.0)
        return abar_prev**0.5, rest**0.5

    def pair_distribution(
        self, eps: Tensor, x_t: Tensor, t: Tensor, t_prev: Tensor, eta: float, min_std: float
    ) -> tuple[Tensor, Tensor]:
        """`step_distribution` for a batch of (state, step) pairs, each at its own (t, t_prev) (B,): the mean
        (B, H, A) and the std (B, 1, 1), so that one denoiser call evaluates many denoising steps at once.
        The same formulas, in fp32 whatever the denoiser's precision, their coefficients in float64 as the
        one-step numbers are."""
        view = (-1, *([1] * (x_t.ndim - 1)))
        table = self.alphas_cumprod.to(x_t.device, torch.float64)
        abar_t = table[t].view(view)
        clean = t_prev < 0  # the last step ends at a^0, where abar = 1
        abar_prev = torch.where(clean, 1.0, table[t_prev.clamp(min=0)]).view(view)
        eps = eps.float()
        x0 = (x_t - (1.0 - abar_t).sqrt().float() * eps) / abar_t.sqrt().float()
        if self.clip_sample:
            x0 = x0.clamp(-self.clip_sample_range, self.clip_sample_range)
        variance = ((1.0 - abar_prev) / (1.0 - abar_t) * (1.0 - abar_t / abar_prev)).clamp(min=0.0)
        sigma = eta * variance.sqrt()
        x0_coeff, other_coeff = self._mean_coefficients(abar_t, abar_prev, sigma)
        other = x_t if self.posterior == "ddpm" else eps
        mean = x0_coeff.float() * x0 + other_coeff.float() * other
        return mean, sigma.clamp(min=min_std).float()

    def add_noise(self, x0: Tensor, noise: Tensor, t: Tensor) -> Tensor:
        """a^k = sqrt(abar_k) a^0 + sqrt(1 - abar_k) eps, for a batch of timesteps t (B,)."""
        abar = self.alphas_cumprod.to(x0.device)[t].view(-1, *([1] * (x0.ndim - 1)))
        return abar.sqrt() * x0 + (1.0 - abar).sqrt() * noise


def diffusion_loss(
    eps_fn_batched: Callable[[Tensor, Tensor, Tensor], Tensor],
    x0: Tensor,
    cond: Tensor,
    schedule: NoiseSchedule,
    noise: Tensor | None = None,
    t: Tensor | None = None,
) -> Tensor:
    """Per-sample epsilon-prediction loss E||eps - eps_theta(a^k, s, k)||^2, k ~ U{0..K-1}: shape (B,).

    The same function is L_pre (pre-training) and L_BC (the fine-tuner's regulariser on the target buffer).
    `eps_fn_batched` takes a tensor of timesteps (B,), unlike the per-step `EpsFn` of the sampler.
    """
    if noise is None:
        noise = torch.randn_like(x0)
    if t is None:
        t = torch.randint(0, schedule.num_train_timesteps, (x0.shape[0],), device=x0.device)
    pred = eps_fn_batched(schedule.add_noise(x0, noise, t), t, cond)
    return (pred - noise).pow(2).flatten(1).mean(dim=1)


def gaussian_log_prob(
    x: Tensor,
    mean: Tensor,
    std: float | Tensor,
    mask: Tensor | None = None,
    clamp: tuple[float | None, float | None] | None = None,
) -> Tensor:
    """log N(x; mean, std^2 I) summed over all but the batch dimension: (B,).

    `std` is a number or one per sample (broadcastable to x). `mask` (broadcastable to x[0], e.g. (H, 1))
    keeps only some dims in the sum: the executed actions of a chunk, whose probability is what the env's
    reward is evidence about (DPPO). `clamp` = (min, max) bounds each element's log-density before the sum
    (DPPO's guard: one far-off dimension cannot blow up a ratio)."""
    z = (x - mean) / std
    log_std = torch.log(std) if isinstance(std, Tensor) else math.log(std)
    log_p = -0.5 * z.pow(2) - log_std - 0.5 * _LOG_2PI
    if clamp is not None and (clamp[0] is not None or clamp[1] is not None):
        log_p = log_p.clamp(min=clamp[0], max=clamp[1])
    if mask is not None:
        log_p = log_p * mask
    return log_p.flatten(1).sum(dim=1)


@dataclass
class ChainSample:
    """A sampled denoising chain. chain[:, 0] is a^K (pure noise), chain[:, -1] is the action chunk a^0."""

    chain: Tensor  # (B, S + 1, H, A)
    log_probs: Tensor | None  # (B, S): log pi(chain[:, i + 1] | chain[:, i], s); None when deterministic
    timesteps: list[int]  # the S training timesteps of the steps, noisiest first

    @property
    def actions(self) -> Tensor:
        return self.chain[:, -1]


def sample(
    eps_fn: EpsFn,
    cond: Tensor,
    schedule: NoiseSchedule,
    shape: tuple[int, int],
    num_steps: int,
    eta: float = 0.0,
    min_std: float = 0.0,
    noise: Tensor | None = None,
    generator: torch.Generator | None = None,
    record_chain: bool = False,
    log_prob_mask: Tensor | None = None,
    noise_clip: float | None = None,
    log_prob_clamp: tuple[float | None, float | None] | None = None,
) -> ChainSample:
    """Run the reverse chain from a^K ~ N(0, I). With eta = min_std = 0 it is deterministic DDIM.

    `record_chain=True` keeps every intermediate a^k and the per-step log-probs, which the fine-tuner stores;
    `log_prob_mask` restricts those log-probs to some dims and `log_prob_clamp` bounds each element of them
    (`gaussian_log_prob`). `noise_clip` clips each step's standard-normal noise to [-c, c] (DPPO's guard: no
    sampled step lands where the density, and so the PPO ratio, is extreme).
    """
    batch = cond.shape[0]
    x = noise if noise is not None else torch.randn((batch, *shape), generator=generator, device=cond.device)
    steps = schedule.timesteps(num_steps)
    chain = [x] if record_chain else None
    log_probs = []
    stochastic = max(eta, min_std) > 0
    for t, t_prev in schedule.step_pairs(num_steps):
        mean, std = schedule.step_distribution(eps_fn(x, t, cond), x, t, t_prev, eta, min_std)
        if std > 0:
            z = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
            if noise_clip is not None:
                z = z.clamp(-noise_clip, noise_clip)
            x = mean + std * z
        else:
            x = mean
        if record_chain:
            chain.append(x)
            if stochastic:
                log_probs.append(gaussian_log_prob(x, mean, std, log_prob_mask, log_prob_clamp))
    if not record_chain:
        return ChainSample(chain=x.unsqueeze(1), log_probs=None, timesteps=steps)
    return ChainSample(
        chain=torch.stack(chain, dim=1),
        log_probs=torch.stack(log_probs, dim=1) if stochastic else None,
        timesteps=steps,
    )


def chain_log_probs(
    eps_fn: EpsFn,
    cond: Tensor,
    chain: Tensor,
    schedule: NoiseSchedule,
    num_steps: int,
    eta: float,
    min_std: float,
    step_indices: list[int] | None = None,
    log_prob_mask: Tensor | None = None,
    log_prob_clamp: tuple[float | None, float | None] | None = None,
) -> Tensor:
    """Re-compute log pi_theta(a^{k-1} | a^k, s) of a stored chain (B, S+1, H, A) under the current weights,
    one denoiser call per step (`pair_log_probs` evaluates many steps in one call).

    `step_indices` restricts the computation to some steps (the fine-tuned last K'), `log_prob_mask` to some
    dims; returns (B, len(steps)).
    """
    if max(eta, min_std) <= 0:
        raise ValueError("log-probs need a stochastic sampler: set eta > 0 or min_std > 0")
    pairs = schedule.step_pairs(num_steps)
    if chain.shape[1] != len(pairs) + 1:
        raise ValueError(f"chain has {chain.shape[1]} states, expected num_steps + 1 = {len(pairs) + 1}")
    indices = list(range(len(pairs))) if step_indices is None else step_indices
    out = []
    for i in indices:
        t, t_prev = pairs[i]
        x_t = chain[:, i]
        mean, std = schedule.step_distribution(eps_fn(x_t, t, cond), x_t, t, t_prev, eta, min_std)
        out.append(gaussian_log_prob(chain[:, i + 1], mean, std, log_prob_mask, log_prob_clamp))
    return torch.stack(out, dim=1)


def pair_log_probs(
    eps_fn_batched: Callable[[Tensor, Tensor, Tensor], Tensor],
    cond: Tensor,
    x_t: Tensor,
    x_next: Tensor,
    t: Tensor,
    t_prev: Tensor,
    schedule: NoiseSchedule,
    eta: float,
    min_std: float,
    log_prob_mask: Tensor | None = None,
    log_prob_clamp: tuple[float | None, float | None] | None = None,
) -> Tensor:
    """log pi_theta(x_next | x_t, s) of B (state, denoising step) pairs in one denoiser call: pair b is the
    step t[b] -> t_prev[b] of some stored chain, with its condition cond[b]. Equal to `chain_log_probs` on
    the same steps; batching them is what makes the fine-tuner's update one call per minibatch (DPPO)."""
    if max(eta, min_std) <= 0:
        raise ValueError("log-probs need a stochastic sampler: set eta > 0 or min_std > 0")
    mean, std = schedule.pair_distribution(eps_fn_batched(x_t, t, cond), x_t, t, t_prev, eta, min_std)
    return gaussian_log_prob(x_next, mean, std, log_prob_mask, log_prob_clamp)
