"""The target buffer of BC regularisation (docs/method.md §3): the agent's own successful experience.

It holds (normalised observation window, sampled chunk a^0) pairs of successful episodes only: seeded with the
pre-trained planner's successful rollouts, then every successful online episode; FIFO, bounded.
"""

from __future__ import annotations

import torch
from torch import Tensor

from lerobot_sodp.finetune.tasks import per_task_state


class TargetBuffer:
    """Ring buffer of `capacity` pairs; tensors allocated once: obs[k] (capacity, T_o, ...),
    chunks (capacity, H, A)."""

    def __init__(self, capacity: int, obs_shapes: dict[str, tuple[int, ...]], chunk_shape: tuple[int, int]):
        if capacity < 1:
            raise ValueError(f"target buffer capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self.obs = {k: torch.zeros((capacity, *shape)) for k, shape in obs_shapes.items()}
        self.chunks = torch.zeros((capacity, *chunk_shape))
        self.size = 0
        self.next = 0  # write position
        self.n_episodes_added = 0

    def __len__(self) -> int:
        return self.size

    def add_episode(self, obs: dict[str, Tensor], chunks: Tensor) -> None:
        """Append one successful episode's chunks (n, ...); the oldest pairs are overwritten when full."""
        n = chunks.shape[0]
        if n == 0:
            return
        if set(obs) != set(self.obs):
            raise ValueError(f"target buffer expects observation keys {sorted(self.obs)}, got {sorted(obs)}")
        if n > self.capacity:  # only the most recent `capacity` pairs can survive anyway
            obs = {k: v[-self.capacity :] for k, v in obs.items()}
            chunks, n = chunks[-self.capacity :], self.capacity
        idx = (self.next + torch.arange(n)) % self.capacity
        for k, v in obs.items():
            self.obs[k][idx] = v.to(self.obs[k].dtype)
        self.chunks[idx] = chunks.to(self.chunks.dtype)
        self.next = int((self.next + n) % self.capacity)
        self.size = min(self.size + n, self.capacity)
        self.n_episodes_added += 1

    def sample(
        self, batch_size: int, generator: torch.Generator | None = None
    ) -> tuple[dict[str, Tensor], Tensor]:
        if self.size == 0:
            raise ValueError("the target buffer is empty")
        idx = torch.randint(0, self.size, (batch_size,), generator=generator)
        return {k: v[idx] for k, v in self.obs.items()}, self.chunks[idx]

    def state_dict(self) -> dict:
        return {
            "obs": {k: v[: self.size].clone() for k, v in self.obs.items()},
            "chunks": self.chunks[: self.size].clone(),
            "size": self.size,
            "next": self.next,
            "n_episodes_added": self.n_episodes_added,
        }

    def load_state_dict(self, state: dict) -> None:
        size = int(state["size"])
        if size > self.capacity:
            raise ValueError(
                f"saved target buffer holds {size} pairs, more than --finetune.target_size={self.capacity}"
            )
        for k in self.obs:
            self.obs[k][:size] = state["obs"][k]
        self.chunks[:size] = state["chunks"]
        self.size, self.next = size, int(state["next"]) % self.capacity
        self.n_episodes_added = int(state["n_episodes_added"])


def episode_segments(dones: Tensor, chunk_success: Tensor) -> list[tuple[int, int, int, bool, bool]]:
    """Split a rollout (T, N) into episodes: (env, start, stop, success, finished), stop exclusive.

    `dones[t, e]`: the episode of env e ended during chunk t; `chunk_success[t, e]`: a step of chunk t
    succeeded. The last segment of each env may be cut by the end of the rollout (finished=False); it counts
    as successful if it already succeeded.
    """
    n_steps, n_envs = dones.shape
    out = []
    for e in range(n_envs):
        start = 0
        for t in range(n_steps):
            if bool(dones[t, e]) or t == n_steps - 1:
                success = bool(chunk_success[start : t + 1, e].any())
                out.append((e, start, t + 1, success, bool(dones[t, e])))
                start = t + 1
    return out


class TaskTargetBuffers:
    """One FIFO `TargetBuffer` per task, sampled evenly over the tasks that hold any pairs.

    Multi-task fine-tuning keeps the buffers apart so that an easy task's many successes do not push a hard
    task's few out of a shared FIFO, and so that BC sees every task that has succeeded in equal share. Each
    task's buffer has the full `capacity` (--finetune.target_size is per task). With one task this is
    exactly one `TargetBuffer`.
    """

    def __init__(
        self,
        tasks: list[str],
        capacity: int,
        obs_shapes: dict[str, tuple[int, ...]],
        chunk_shape: tuple[int, int],
    ):
        if not tasks:
            raise ValueError("the target buffers need at least one task")
        self.buffers = {t: TargetBuffer(capacity, obs_shapes, chunk_shape) for t in tasks}

    def __len__(self) -> int:
        return sum(len(b) for b in self.buffers.values())

    @property
    def n_episodes_added(self) -> int:
        return sum(b.n_episodes_added for b in self.buffers.values())

    def sizes(self) -> dict[str, int]:
        return {t: len(b) for t, b in self.buffers.items()}

    def add_episode(self, task: str, obs: dict[str, Tensor], chunks: Tensor) -> None:
        if task not in self.buffers:
            raise KeyError(f"no target buffer for task '{task}'; tasks: {sorted(self.buffers)}")
        self.buffers[task].add_episode(obs, chunks)

    def sample(
        self, batch_size: int, generator: torch.Generator | None = None
    ) -> tuple[dict[str, Tensor], Tensor]:
        """`batch_size` pairs: an equal share from each non-empty task (the remainder to randomly drawn
        tasks), uniform within a task."""
        filled = [t for t, b in self.buffers.items() if len(b)]
        if not filled:
            raise ValueError("the target buffer is empty")
        share, extra = divmod(batch_size, len(filled))
        # (no draw when the tasks divide the batch: a one-task run samples exactly as a TargetBuffer does)
        lucky = set(torch.randperm(len(filled), generator=generator)[:extra].tolist()) if extra else set()
        parts = [
            self.buffers[t].sample(share + (i in lucky), generator)
            for i, t in enumerate(filled)
            if share + (i in lucky) > 0
        ]
        obs = {k: torch.cat([p[0][k] for p in parts]) for k in parts[0][0]}
        return obs, torch.cat([p[1] for p in parts])

    def state_dict(self) -> dict:
        return {"tasks": {t: b.state_dict() for t, b in self.buffers.items()}}

    def load_state_dict(self, state: dict) -> None:
        """Also reads a single `TargetBuffer`'s state (a one-task checkpoint of an earlier version)."""
        states = per_task_state(state, list(self.buffers), "target buffer")
        for t, b in self.buffers.items():
            b.load_state_dict(states[t])
