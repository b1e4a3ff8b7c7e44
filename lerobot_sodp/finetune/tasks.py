"""Multi-task fine-tuning: which env runs which task, and the per-task state of a checkpoint.

One planner is fine-tuned on several tasks at once with no task id: it must tell them apart from the state,
as in pre-training. Every iteration gives every task envs (round-robin over the env workers); rewards are
scaled and advantages standardised within each task (`advantages.py`). With one task all of this reduces to
the single-task fine-tuner.
"""

from __future__ import annotations

import torch
from torch import Tensor


def assign_tasks(tasks: list[str], n_envs: int) -> list[str]:
    """Env i runs tasks[i % len(tasks)]: each task gets n_envs // len(tasks) envs or one more."""
    if n_envs < len(tasks):
        raise ValueError(
            f"multi-task fine-tuning runs every task in every iteration: --finetune.n_envs={n_envs} must be "
            f">= the number of tasks ({len(tasks)}: {tasks})"
        )
    return [tasks[i % len(tasks)] for i in range(n_envs)]


def envs_by_task(env_tasks: list[str]) -> dict[str, Tensor]:
    """task -> the env indices (columns of a (T, N) rollout tensor) that run it, in task order."""
    out: dict[str, list[int]] = {}
    for i, t in enumerate(env_tasks):
        out.setdefault(t, []).append(i)
    return {t: torch.tensor(cols) for t, cols in out.items()}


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
