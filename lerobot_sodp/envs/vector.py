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


def make_eval_envs(env_cfg, n_envs: int, use_async: bool) -> dict[str, dict[int, gym.vector.VectorEnv]]:
    """{task_name: {0: VectorEnv}}, one group per task, as lerobot-eval expects for multi-task suites.

    Async groups start their worker processes only when first used (LeRobot's own lazy vector env, which
    lerobot-eval closes after each task): eagerly, `--env.task=mt50` would start 50 x n_envs workers at once.
    """
    from lerobot.envs.utils import _LazyAsyncVectorEnv

    out = {}
    for name in env_cfg.task_names():

        def make_one(name: str = name) -> gym.Env:
            return env_cfg.make_single_env(name)

        if use_async and n_envs > 1:
            out[name] = {0: _LazyAsyncVectorEnv([make_one] * n_envs)}
        else:
            out[name] = {0: make_vector_env(make_one, n_envs, use_async=False)}
    return out
