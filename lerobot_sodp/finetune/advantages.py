"""Advantages over chunks: GAE with a state critic (the default, as DPPO), or the whitened chunk reward
(DDPO), plus the running scale of the discounted return that keeps the critic's targets near unit size.

Each chunk is one step of the env MDP. An episode ends in a chunk either by a true termination (the return
stops there) or by the time limit (truncation: the return goes on, so it is bootstrapped from V of the last
observation window); only terminations zero the next value.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor


def whiten(x: Tensor, eps: float = 1e-8) -> Tensor:
    """Per-batch standardisation."""
    if x.numel() < 2:
        return x - x.mean()
    return (x - x.mean()) / (x.std() + eps)


def next_state_values(
    values: Tensor, last_value: Tensor, final_values: Tensor, terminated: Tensor, truncated: Tensor
) -> Tensor:
    """V of the state each chunk led to, (T, N): V(obs[t+1]) within an episode, V(last window) after a
    truncation, 0 after a termination, `last_value` (N,) after the rollout's last chunk.

    values (T, N) are V(obs[t]); final_values (T, N) are V of the window an episode ended on (used where
    truncated)."""
    nxt = torch.cat([values[1:], last_value.unsqueeze(0)])
    nxt = torch.where(truncated, final_values, nxt)
    return torch.where(terminated, torch.zeros_like(nxt), nxt)


def gae(
    rewards: Tensor, values: Tensor, next_values: Tensor, episode_ends: Tensor, gamma: float, lam: float
) -> tuple[Tensor, Tensor]:
    """Generalised advantage estimation over chunks (T, N): returns (advantages, lambda-returns).

    next_values[t] is V of the state chunk t led to (`next_state_values`); episode_ends[t] (terminated or
    truncated) stops the lambda-sum from reaching into the next episode."""
    advantages = torch.zeros_like(rewards)
    last = torch.zeros_like(rewards[0])
    for t in reversed(range(rewards.shape[0])):
        delta = rewards[t] + gamma * next_values[t] - values[t]
        last = delta + gamma * lam * (~episode_ends[t]).float() * last
        advantages[t] = last
    return advantages, advantages + values


def explained_variance(pred: Tensor, target: Tensor) -> float:
    """1 - Var[target - pred] / Var[target]; nan when the target is constant."""
    var = target.var()
    return float("nan") if var == 0 else float(1.0 - (target - pred).var() / var)


class ReturnScaler:
    """Divides rewards by the running std of the discounted return (DPPO's `reward_scale_running`).

    The return is accumulated forward along each env's chunks, restarting at episode ends; its moments are
    merged over every rollout so far (and over processes, through `reduce_sum`), so the scale changes slowly
    and is the same on every process."""

    def __init__(self, gamma: float, eps: float = 1e-8):
        self.gamma, self.eps = gamma, eps
        self.count, self.mean, self.var = 0.0, 0.0, 1.0

    @property
    def std(self) -> float:
        return math.sqrt(self.var + self.eps)

    def update(
        self, rewards: Tensor, episode_ends: Tensor, reduce_sum: Callable[[float], float] = float
    ) -> None:
        running = torch.zeros_like(rewards[0], dtype=torch.float64)
        returns = []
        for t in range(rewards.shape[0]):
            running = self.gamma * running + rewards[t].double()
            returns.append(running.clone())
            running = running * (~episode_ends[t]).double()
        g = torch.stack(returns)
        n, s, sq = reduce_sum(g.numel()), reduce_sum(g.sum().item()), reduce_sum(g.pow(2).sum().item())
        if n == 0:
            return
        batch_mean = s / n
        batch_var = max(sq / n - batch_mean**2, 0.0)
        total = self.count + n
        delta = batch_mean - self.mean
        m2 = self.var * self.count + batch_var * n + delta**2 * self.count * n / total
        self.mean += delta * n / total
        self.var, self.count = m2 / total, total

    def scale(self, rewards: Tensor) -> Tensor:
        return rewards / self.std

    def state_dict(self) -> dict:
        return {"count": self.count, "mean": self.mean, "var": self.var}

    def load_state_dict(self, state: dict) -> None:
        self.count, self.mean, self.var = float(state["count"]), float(state["mean"]), float(state["var"])
