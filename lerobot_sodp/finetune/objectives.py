"""The fine-tune objective (SODP.md §3): PPO's clipped surrogate at every fine-tuned denoising step,
advantages from the chunk reward, and the regularisers `bc | kl | pretrain` (`none` adds nothing).

Small pure functions over tensors; the trainer composes them. The regularisers call the same functions as
pre-training (`diffusion_loss`) and the sampler (`ddim_step_distribution`), so what is regularised is exactly
what the policy samples from.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from lerobot_sodp import diffusion


def ppo_loss(
    new_log_probs: Tensor,
    old_log_probs: Tensor,
    advantages: Tensor,
    clip_eps: float,
    log_prob_scale: float = 1.0,
) -> tuple[Tensor, dict]:
    """Clipped surrogate E_t mean_k max(-A_t rho_k, -A_t clip(rho_k, 1-eps, 1+eps)).

    new/old_log_probs: (B, K') per fine-tuned denoising step; advantages: (B,), shared by all steps of a
    chunk.
    Averaging over k (instead of the paper's sum) keeps the learning rate independent of K'.
    `log_prob_scale` multiplies the log-ratio: 1 / (H * A) makes it the per-dimension mean log-ratio of the
    chunk (DPPO's choice), so that `clip_eps` bounds a per-dimension ratio rather than one over H * A dims.
    """
    log_ratio = (new_log_probs - old_log_probs) * log_prob_scale
    ratio = log_ratio.exp()
    adv = advantages.unsqueeze(1)
    surrogate = torch.maximum(-adv * ratio, -adv * ratio.clamp(1.0 - clip_eps, 1.0 + clip_eps))
    loss = surrogate.mean()
    with torch.no_grad():
        stats = {
            # k3 estimator of KL(old || new) (Schulman), as CleanRL logs it.
            "approx_kl": ((ratio - 1.0) - log_ratio).mean().item(),
            "clipfrac": ((ratio - 1.0).abs() > clip_eps).float().mean().item(),
            "ratio_mean": ratio.mean().item(),
            "ratio_min": ratio.min().item(),
            "ratio_max": ratio.max().item(),
        }
    return loss, stats


def whiten(x: Tensor, eps: float = 1e-8) -> Tensor:
    """Per-batch standardisation (DDPO's advantage for chunk rewards)."""
    if x.numel() < 2:
        return x - x.mean()
    return (x - x.mean()) / (x.std() + eps)


def gae(
    rewards: Tensor, values: Tensor, dones: Tensor, next_value: Tensor, gamma: float, lam: float
) -> tuple[Tensor, Tensor]:
    """GAE over chunks, as CleanRL: rewards/values/dones (T, N) with dones[t] = the episode ended after
    chunk t.

    next_value (N,) bootstraps the episodes still running when the rollout ends. Returns (advantages,
    returns).
    """
    n_steps = rewards.shape[0]
    advantages = torch.zeros_like(rewards)
    last = torch.zeros_like(next_value)
    for t in reversed(range(n_steps)):
        next_values = next_value if t == n_steps - 1 else values[t + 1]
        not_done = 1.0 - dones[t].float()
        delta = rewards[t] + gamma * next_values * not_done - values[t]
        last = delta + gamma * lam * not_done * last
        advantages[t] = last
    return advantages, advantages + values


def explained_variance(pred: Tensor, target: Tensor) -> float:
    """1 - Var[target - pred] / Var[target]; nan when the target is constant."""
    var = target.var()
    return float("nan") if var == 0 else float(1.0 - (target - pred).var() / var)


def bc_loss(policy, net, obs: dict[str, Tensor], chunks: Tensor) -> Tensor:
    """L_BC: the pre-training loss L_pre (same function) on (observation window, a^0) pairs of the target
    buffer."""
    cond = policy.encode_observations(obs, net)
    return diffusion.diffusion_loss(net.eps_batched, chunks, cond, policy.schedule).mean()


def step_kl_to_reference(
    policy, net, ref_net, obs: dict[str, Tensor], chain: Tensor, step_indices: list[int]
) -> Tensor:
    """Mean over samples of the per-step Gaussian KL(pi_theta || pi_ref) summed over the fine-tuned steps.

    Both step distributions share the std (it depends on the schedule only), so
    KL = ||mu - mu_ref||^2 / (2 std^2).
    """
    cfg, schedule = policy.config, policy.schedule
    steps = schedule.timesteps(cfg.num_inference_steps)
    cond = policy.encode_observations(obs, net)
    with torch.no_grad():
        ref_cond = policy.encode_observations(obs, ref_net)
    total = torch.zeros(chain.shape[0], device=chain.device)
    for i in step_indices:
        t, t_prev = steps[i], (steps[i + 1] if i + 1 < len(steps) else -1)
        x_t = chain[:, i]
        mean, std = diffusion.ddim_step_distribution(
            schedule, net.eps(x_t, t, cond), x_t, t, t_prev, cfg.chain_eta, cfg.chain_min_std
        )
        with torch.no_grad():
            ref_mean, _ = diffusion.ddim_step_distribution(
                schedule, ref_net.eps(x_t, t, ref_cond), x_t, t, t_prev, cfg.chain_eta, cfg.chain_min_std
            )
        total = total + (mean - ref_mean).pow(2).flatten(1).sum(dim=1) / (2.0 * std**2)
    return total.mean()


class StateCritic(nn.Module):
    """V(s): MLP over the flattened normalised state windows (the `gae` advantage only)."""

    def __init__(self, in_dim: int, hidden_dim: int = 256):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(in_dim, hidden_dim),
            nn.Tanh(),
            nn.Linear(hidden_dim, hidden_dim),
            nn.Tanh(),
            nn.Linear(hidden_dim, 1),
        )

    @staticmethod
    def features(obs: dict[str, Tensor], keys: list[str]) -> Tensor:
        return torch.cat([obs[k].flatten(1) for k in keys], dim=1)

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x).squeeze(-1)
