"""The fine-tune objective (docs/method.md §3): PPO's clipped surrogate at every fine-tuned denoising step,
and the regularisers `bc | kl | pretrain` (`none` adds nothing); the state critic of the GAE advantage
and its loss.

Small pure functions over tensors; the trainer composes them. `model` is any `finetune.chain.Denoiser`.
The regularisers call the same methods as pre-training (`model.loss`: SODPPlanner's, or LeRobot's
DiffusionModel.compute_loss) and the sampler (`NoiseSchedule.step_distribution`), so what is regularised is
exactly what the policy samples from. Every term is a mean per action dimension (and per denoising step), so
that lambda weighs them alike.
"""

from __future__ import annotations

import contextlib
import math

import torch
from torch import Tensor, nn

from lerobot_sodp.finetune.chain import Denoiser


def denoising_clip_schedule(n_steps: int, clip_eps: float, clip_eps_base: float, rate: float) -> Tensor:
    """PPO clip range per fine-tuned denoising step (noisiest first): from `clip_eps_base` at the noisiest
    step up to `clip_eps` at the last one, exponentially in between (DPPO: early steps' ratios are sharp)."""
    if n_steps == 1:
        return torch.tensor([clip_eps])
    t = torch.arange(n_steps, dtype=torch.float32) / (n_steps - 1)
    return clip_eps_base + (clip_eps - clip_eps_base) * (torch.exp(rate * t) - 1) / (math.exp(rate) - 1)


def denoising_discount(n_steps: int, gamma_denoising: float) -> Tensor:
    """Advantage weight per fine-tuned denoising step (noisiest first): gamma_denoising^(K'-1-i), so the step
    that makes the action counts fully and the noisy early ones less (DPPO's denoising-MDP discount)."""
    return torch.tensor([gamma_denoising ** (n_steps - 1 - i) for i in range(n_steps)], dtype=torch.float32)


def ppo_loss(
    new_log_probs: Tensor,
    old_log_probs: Tensor,
    advantages: Tensor,
    clip_eps: float | Tensor,
    log_prob_scale: float = 1.0,
    step_weights: Tensor | None = None,
) -> tuple[Tensor, dict]:
    """Clipped surrogate E max(-A rho, -A clip(rho, 1-eps, 1+eps)) over (chunk, denoising step) pairs.

    Either laid out per chunk: new/old_log_probs (B, K'), one per fine-tuned denoising step, advantages (B,)
    shared by the steps of a chunk, `clip_eps` a number or one per step (K',); or as a flat batch of pairs:
    new/old_log_probs (M,), advantages (M,), `clip_eps` a number or one per pair (M,). `step_weights` (one per
    step, or per pair) multiply the advantages. The mean over pairs (instead of the paper's sum over k) keeps
    the learning rate independent of K', and makes both layouts the same loss on the same pairs.
    `log_prob_scale` multiplies the log-ratio: 1 / (number of dims) makes it the per-dimension mean log-ratio
    of the chunk (DPPO's choice), so that `clip_eps` bounds a per-dimension ratio.
    """
    log_ratio = (new_log_probs - old_log_probs) * log_prob_scale
    ratio = log_ratio.exp()
    adv = advantages.unsqueeze(-1) if advantages.ndim < ratio.ndim else advantages
    if step_weights is not None:
        adv = adv * step_weights.to(adv.device)
    eps = torch.as_tensor(clip_eps, dtype=ratio.dtype, device=ratio.device)
    surrogate = torch.maximum(-adv * ratio, -adv * torch.clamp(ratio, 1.0 - eps, 1.0 + eps))
    loss = surrogate.mean()
    with torch.no_grad():
        stats = {
            # k3 estimator of KL(old || new) (Schulman), as CleanRL logs it.
            "approx_kl": ((ratio - 1.0) - log_ratio).mean().item(),
            "clipfrac": ((ratio - 1.0).abs() > eps).float().mean().item(),
            "ratio_mean": ratio.mean().item(),
            "ratio_min": ratio.min().item(),
            "ratio_max": ratio.max().item(),
        }
    return loss, stats


def bc_loss(model: Denoiser, obs: dict[str, Tensor], chunks: Tensor) -> Tensor:
    """L_BC: the pre-training loss L_pre (the same method) on (observation window, a^0) pairs of the target
    buffer."""
    return model.loss(obs, chunks)


def pair_kl_to_reference(
    model: Denoiser,
    ref: Denoiser,
    obs: dict[str, Tensor],
    x_t: Tensor,
    t: Tensor,
    t_prev: Tensor,
    autocast=None,
    eta: float | None = None,
    min_std: float | None = None,
) -> Tensor:
    """Per-step Gaussian KL(pi_theta || pi_ref) at (state, denoising step) pairs, a mean per action dimension
    over the pairs (the scale of the PPO term and of L_BC, so lambda means the same for every regulariser).

    Both step distributions share the std (it depends on the schedule only), so
    KL = ||mu - mu_ref||^2 / (2 std^2), here divided by the H x A dims of the chunk. `autocast` is the
    denoiser's precision context (`FineTunedChain.autocast`); `eta` / `min_std` the chain's sampler
    (`FineTunedChain.sampler`; None: an SODP planner's own chain_eta / chain_min_std)."""
    schedule = model.schedule
    eta = model.config.chain_eta if eta is None else eta
    min_std = model.config.chain_min_std if min_std is None else min_std
    with autocast if autocast is not None else contextlib.nullcontext():
        eps = model.eps_batched(x_t, t, model.encode(obs))
        with torch.no_grad():
            ref_eps = ref.eps_batched(x_t, t, ref.encode(obs))
    mean, std = schedule.pair_distribution(eps, x_t, t, t_prev, eta, min_std)
    ref_mean, _ = schedule.pair_distribution(ref_eps, x_t, t, t_prev, eta, min_std)
    return ((mean - ref_mean).pow(2) / (2.0 * std**2)).flatten(1).mean(dim=1).mean()


class StateCritic(nn.Module):
    """V(s): MLP over the flattened normalised state windows (the `gae` advantage only; DPPO's sizes)."""

    def __init__(self, in_dim: int, hidden_dim: int = 256, n_layers: int = 3):
        super().__init__()
        layers: list[nn.Module] = []
        for i in range(n_layers):
            layers += [nn.Linear(in_dim if i == 0 else hidden_dim, hidden_dim), nn.Mish()]
        self.net = nn.Sequential(*layers, nn.Linear(hidden_dim, 1))

    @staticmethod
    def features(obs: dict[str, Tensor], keys: list[str]) -> Tensor:
        return torch.cat([obs[k].flatten(1) for k in keys], dim=1)

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x).squeeze(-1)


def value_loss(critic: StateCritic, obs: dict[str, Tensor], returns: Tensor, keys: list[str]) -> Tensor:
    """The critic's regression to the lambda-returns: 0.5 * mean squared error."""
    return 0.5 * (critic(StateCritic.features(obs, keys)) - returns).pow(2).mean()
