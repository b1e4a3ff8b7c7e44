"""Multi-task fine-tuning: which env runs which task, and the per-task parts of the advantage.

One planner is fine-tuned on several tasks at once with no task id: it must tell them apart from the state,
as in pre-training. Every iteration gives every task envs (round-robin over the env workers), and rewards
are scaled and advantages standardised within each task, so a task with large dense rewards does not drown
the others' gradient. With one task all of this reduces to the single-task fine-tuner.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from lerobot_sodp.finetune.advantages import ReturnScaler, whiten


def assign_tasks(tasks: list[str], n_envs: int) -> list[str]:
    """Env i runs tasks[i % len(tasks)]: each task gets n_envs // len(tasks) envs or one more."""
    if n_envs < len(tasks):
        raise ValueError(
            f"multi-task fine-tuning runs every task in every iteration: --finetune.n_envs={n_envs} must be "
            f">= the number of tasks ({len(tasks)}: {tasks})"
        )
    return [tasks[i % len(tasks)] for i in range(n_envs)]


def task_columns(env_tasks: list[str]) -> dict[str, Tensor]:
    """task -> the env indices (columns of a (T, N) rollout tensor) that run it, in task order."""
    out: dict[str, list[int]] = {}
    for i, t in enumerate(env_tasks):
        out.setdefault(t, []).append(i)
    return {t: torch.tensor(cols) for t, cols in out.items()}


def whiten_per_task(x: Tensor, columns: dict[str, Tensor]) -> Tensor:
    """Standardise a (T, N) tensor within each task's columns."""
    out = torch.empty_like(x)
    for cols in columns.values():
        out[:, cols] = whiten(x[:, cols])
    return out


def per_task_state(state: dict, tasks: list[str], what: str) -> dict:
    """{task: state} from a per-task container's `state_dict` ({"tasks": {...}}); a one-task run also reads
    the plain state an earlier version saved. `what` names the container in errors."""
    if "tasks" not in state:
        if len(tasks) != 1:
            raise ValueError(f"a one-task {what} cannot be restored into a multi-task run")
        return {tasks[0]: state}
    saved, wanted = sorted(state["tasks"]), sorted(tasks)
    if saved != wanted:
        raise ValueError(f"the checkpoint's {what}s are of tasks {saved}, this run's {wanted}")
    return state["tasks"]


class TaskReturnScalers:
    """A `ReturnScaler` per task: each task's rewards are divided by the running std of its own discounted
    return (Meta-World's dense rewards differ in scale between tasks)."""

    def __init__(self, tasks: list[str], gamma: float):
        self.scalers = {t: ReturnScaler(gamma) for t in tasks}

    def update_and_scale(
        self,
        rewards: Tensor,
        episode_ends: Tensor,
        columns: dict[str, Tensor],
        reduce_sum: Callable[[float], float] = float,
    ) -> Tensor:
        out = torch.empty_like(rewards)
        for t, cols in columns.items():
            scaler = self.scalers[t]
            scaler.update(rewards[:, cols], episode_ends[:, cols], reduce_sum=reduce_sum)
            out[:, cols] = scaler.scale(rewards[:, cols])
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
