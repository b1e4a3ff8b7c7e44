"""Vectorising our single envs the way LeRobot does (same-step autoreset, forkserver for async)."""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym
from gymnasium.vector import AutoresetMode


def make_vector_env(make_one: Callable[[], gym.Env], n_envs: int, use_async: bool) -> gym.vector.VectorEnv:
    if n_envs < 1:
        raise ValueError(f"n_envs must be >= 1, got {n_envs}")
    fns = [make_one for _ in range(n_envs)]
    if use_async and n_envs > 1:
        return gym.vector.AsyncVectorEnv(fns, autoreset_mode=AutoresetMode.SAME_STEP, context="forkserver")
    return gym.vector.SyncVectorEnv(fns, autoreset_mode=AutoresetMode.SAME_STEP)
