"""The advantage phase: GAE over chunks with a state critic (the default, as DPPO), or the whitened chunk
reward (DDPO), with the running scale of the discounted return that keeps the critic's targets near unit
size.

In multi-task fine-tuning each task's rewards are scaled by its own return scale and its advantages
standardised apart, so a task with large dense rewards does not drown the others' gradient.

Each chunk is one step of the env MDP. An episode ends in a chunk either by a true termination (the return
stops there) or by the time limit (truncation: the return goes on, so it is bootstrapped from V of the last
observation window); only terminations zero the next value.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

from lerobot_sodp.finetune.config import FinetuneConfig
from lerobot_sodp.finetune.objectives import StateCritic
from lerobot_sodp.finetune.storage import RolloutStorage
from lerobot_sodp.finetune.tasks import per_task_state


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


def whiten_per_task(x: Tensor, task_envs: dict[str, Tensor]) -> Tensor:
    """Standardise a (T, N) tensor within each task's columns."""
    out = torch.empty_like(x)
    for envs in task_envs.values():
        out[:, envs] = whiten(x[:, envs])
    return out


class TaskReturnScalers:
    """A `ReturnScaler` per task: each task's rewards are divided by the running std of its own discounted
    return (Meta-World's dense rewards differ in scale between tasks)."""

    def __init__(self, tasks: list[str], gamma: float):
        self.scalers = {t: ReturnScaler(gamma) for t in tasks}

    def update_and_scale(
        self,
        rewards: Tensor,
        episode_ends: Tensor,
        task_envs: dict[str, Tensor],
        reduce_sum: Callable[[float], float] = float,
    ) -> Tensor:
        out = torch.empty_like(rewards)
        for t, envs in task_envs.items():
            scaler = self.scalers[t]
            scaler.update(rewards[:, envs], episode_ends[:, envs], reduce_sum=reduce_sum)
            out[:, envs] = scaler.scale(rewards[:, envs])
        return out

    @property
    def std(self) -> float:
        """The mean over tasks of each task's return std (the one task's own with one task)."""
        return sum(s.std for s in self.scalers.values()) / len(self.scalers)

    def state_dict(self) -> dict:
        return {"tasks": {t: s.state_dict() for t, s in self.scalers.items()}}

    def load_state_dict(self, state: dict) -> None:
        """Also reads a single `ReturnScaler`'s state (a one-task checkpoint of an earlier version)."""
        states = per_task_state(state, list(self.scalers), "return scale")
        for t, s in self.scalers.items():
            s.load_state_dict(states[t])


def critic_values(
    critic: StateCritic,
    keys: list[str],
    obs_shapes: dict[str, tuple[int, ...]],
    device: torch.device,
    obs: dict[str, Tensor],
) -> Tensor:
    """V of observation windows with any leading shape (..., T_o, ...) -> (...): the critic reads the `keys`
    windows, each of shape obs_shapes[key]."""
    lead = obs[keys[0]].shape[: -len(obs_shapes[keys[0]])]
    flat = {k: obs[k].reshape(-1, *obs_shapes[k]).to(device) for k in keys}
    return critic(StateCritic.features(flat, keys)).cpu().view(lead)


@torch.no_grad()
def compute_advantages(
    storage: RolloutStorage,
    ft: FinetuneConfig,
    task_envs: dict[str, Tensor],
    return_scaler: TaskReturnScalers | None,
    values_of: Callable[[dict[str, Tensor]], Tensor] | None,
    reduce_sum: Callable[[float], float] = float,
) -> tuple[Tensor, Tensor | None, Tensor | None]:
    """(advantages, returns, values), each (T, N); returns/values only with a critic (`values_of`: V of
    observation windows, `critic_values`; None: the whitened reward).

    Rewards are divided by the running return std of their task (`return_scaler`, its moments summed over
    processes by `reduce_sum`), then multiplied by the constant reward_scale (in this order, as DPPO: a
    constant applied first would cancel in the std); GAE bootstraps time-limit truncations from V(last
    window) and stops the return at true terminations only. Advantages are standardised within each task
    (`task_envs`: task -> its env columns)."""
    rewards = storage.rewards
    if return_scaler is not None:
        rewards = return_scaler.update_and_scale(rewards, storage.dones, task_envs, reduce_sum=reduce_sum)
    rewards = rewards * ft.reward_scale
    if values_of is None:
        return whiten_per_task(rewards, task_envs), None, None
    values = values_of(storage.obs)
    next_values = next_state_values(
        values,
        values_of(storage.next_obs),
        values_of(storage.final_obs),
        storage.terminated,
        storage.truncated,
    )
    adv, returns = gae(rewards, values, next_values, storage.dones, ft.gamma, ft.gae_lambda)
    return whiten_per_task(adv, task_envs), returns, values
