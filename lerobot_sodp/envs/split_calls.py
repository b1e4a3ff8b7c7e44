"""Vector envs driven in split calls (send, then wait), each failure one error type, and the training envs
as pipelined groups.

Async envs step in their workers between the two calls, so the learner can sample one group's chunks while
another group's workers execute theirs; sync envs run everything in the wait call. Any failure of a call
(a dead or hung worker, an exception in an env) is raised as `EnvWorkerError`, the one error the fine-tuner
answers by restarting the workers.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable

import gymnasium as gym
import numpy as np


class EnvWorkerError(RuntimeError):
    """An env worker died, hung past the timeout or raised: the fine-tuner restarts the workers."""


@contextlib.contextmanager
def _as_worker_error(call: str):
    try:
        yield
    except Exception as e:
        raise EnvWorkerError(f"env {call} failed: {type(e).__name__}: {e}") from e


class SplitVectorEnv:
    """A gymnasium vector env with `*_async` / `*_wait` calls whether or not it is an AsyncVectorEnv; a sync
    env keeps the sent seeds or actions here until the wait call runs them."""

    def __init__(self, vec: gym.vector.VectorEnv):
        self.vec = vec
        self.num_envs = vec.num_envs
        self.single_action_space = vec.single_action_space
        self._is_async = isinstance(vec, gym.vector.AsyncVectorEnv)
        self._pending = None

    def reset_async(self, seeds: list[int]) -> None:
        with _as_worker_error("reset"):
            if self._is_async:
                self.vec.reset_async(seed=seeds)
            else:
                self._pending = seeds

    def reset_wait(self, timeout: float | None):
        with _as_worker_error("reset"):
            if self._is_async:
                return self.vec.reset_wait(timeout=timeout)
            seeds, self._pending = self._pending, None
            return self.vec.reset(seed=seeds)

    def step_async(self, actions: np.ndarray) -> None:
        with _as_worker_error("step"):
            if self._is_async:
                self.vec.step_async(actions)
            else:
                self._pending = actions

    def step_wait(self, timeout: float | None):
        with _as_worker_error("step"):
            if self._is_async:
                return self.vec.step_wait(timeout=timeout)
            actions, self._pending = self._pending, None
            return self.vec.step(actions)

    def reset(self, seeds: list[int], timeout: float | None):
        self.reset_async(seeds)
        return self.reset_wait(timeout)

    def step(self, actions: np.ndarray, timeout: float | None):
        self.step_async(actions)
        return self.step_wait(timeout)

    def close(self, terminate: bool = False) -> None:
        with contextlib.suppress(Exception):  # closing dead workers must not mask the real error
            self.vec.close(terminate=terminate)
        self.vec.closed = True  # nothing left to close when it is garbage-collected


class EnvGroups:
    """The training envs as `n_groups` vector envs of near-equal size, stepped in turn.

    While one group's workers execute their chunks, the learner samples the next group's chunks, so a
    rollout tends to max(policy, env) rather than their sum when the envs leave a core free (its gain on
    the dev machine: docs/decisions/0001-fine-tune-compute-defaults.md).
    Env i of the rollout is env i - offset of its group.
    """

    def __init__(self, make_vec: Callable[[range], gym.vector.VectorEnv], n_envs: int, n_groups: int):
        """`make_vec(envs)`: the vector env of the rollout's envs `envs` (a range of env indices)."""
        n_groups = max(1, min(n_groups, n_envs))
        sizes = [n_envs // n_groups + (g < n_envs % n_groups) for g in range(n_groups)]
        starts = np.cumsum([0, *sizes[:-1]])
        self.slices = [slice(int(a), int(a) + n) for a, n in zip(starts, sizes, strict=True)]
        self.groups: list[SplitVectorEnv] = []
        try:
            for sl in self.slices:
                self.groups.append(SplitVectorEnv(make_vec(range(sl.start, sl.stop))))
        except BaseException:
            self.close()
            raise
        self.num_envs = n_envs
        self.single_action_space = self.groups[0].single_action_space

    def close(self, terminate: bool = False) -> None:
        for group in self.groups:
            group.close(terminate=terminate)
