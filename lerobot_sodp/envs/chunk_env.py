"""An env that executes a whole action chunk per step and observes the policy's window.

`ChunkEnv` makes one step = one executed chunk (one IPC round trip per chunk in an AsyncVectorEnv) and
returns the last T_o observations, padded at reset by repeating the first one, exactly as
`SODPPolicy.select_action`'s queues do. It resets itself at the end of an episode and reports the episode's
outcome in `info` (terminated and truncated apart, with the window the episode ended on, which a time-limit
truncation bootstraps from), so every stored record of a rollout is one clean chunk.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from lerobot_sodp.envs.vector import make_vector_env


class ChunkEnv(gym.Wrapper):
    """One step = one executed chunk (n_action_steps, A); observations = the last n_obs_steps frames."""

    def __init__(self, env: gym.Env, n_obs_steps: int, n_action_steps: int):
        super().__init__(env)
        if not isinstance(env.observation_space, spaces.Dict):
            raise TypeError(f"ChunkEnv needs dict observations, got {type(env.observation_space).__name__}")
        self.n_obs_steps, self.n_action_steps = n_obs_steps, n_action_steps
        self.observation_space = spaces.Dict(
            {
                k: spaces.Box(
                    np.broadcast_to(s.low, (n_obs_steps, *s.shape)).astype(s.dtype),
                    np.broadcast_to(s.high, (n_obs_steps, *s.shape)).astype(s.dtype),
                    dtype=s.dtype,
                )
                for k, s in env.observation_space.spaces.items()
            }
        )
        inner = env.action_space
        self.action_space = spaces.Box(
            np.broadcast_to(inner.low, (n_action_steps, *inner.shape)).astype(inner.dtype),
            np.broadcast_to(inner.high, (n_action_steps, *inner.shape)).astype(inner.dtype),
            dtype=inner.dtype,
        )
        self._history: deque = deque(maxlen=n_obs_steps)
        self._episode_return, self._episode_length, self._episode_success = 0.0, 0, False

    def _window(self) -> dict[str, np.ndarray]:
        return {k: np.stack([o[k] for o in self._history]) for k in self._history[0]}

    def _start_episode(self, obs: dict) -> None:
        self._history.clear()
        self._history.extend([obs] * self.n_obs_steps)
        self._episode_return, self._episode_length, self._episode_success = 0.0, 0, False

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._start_episode(obs)
        window = self._window()
        return window, self._info(info, 0, False, False, False, window)

    def _info(
        self, info: dict, n: int, chunk_success: bool, terminated: bool, truncated: bool, final_window: dict
    ) -> dict:
        return {
            "is_success": bool(info.get("is_success", False)),
            "chunk_success": chunk_success,
            "chunk_env_steps": n,
            "terminated": terminated,
            "truncated": truncated and not terminated,
            "episode_done": terminated or truncated,
            "final_window": final_window,
            "episode_return": self._episode_return,
            "episode_success": self._episode_success,
            "episode_length": self._episode_length,
        }

    def step(self, chunk: np.ndarray):
        chunk = np.clip(
            np.asarray(chunk, dtype=np.float32), self.env.action_space.low, self.env.action_space.high
        )
        total, n, chunk_success, terminated, truncated, info = 0.0, 0, False, False, False, {}
        for action in chunk:
            obs, reward, terminated, truncated, info = self.env.step(action)
            n += 1
            total += float(reward)
            chunk_success = chunk_success or bool(info.get("is_success", False))
            self._history.append(obs)
            if terminated or truncated:
                break
        self._episode_return += total
        self._episode_length += n
        self._episode_success = self._episode_success or chunk_success
        final_window = self._window()
        out_info = self._info(info, n, chunk_success, bool(terminated), bool(truncated), final_window)
        if (
            terminated or truncated
        ):  # reset here: the vector env never auto-resets, records stay one chunk each
            obs, _ = self.env.reset()
            self._start_episode(obs)
            return self._window(), total, False, False, out_info
        return final_window, total, False, False, out_info


def make_chunk_vector_env(
    env_factories: list[Callable[[], gym.Env]],
    n_obs_steps: int,
    n_action_steps: int,
    use_async: bool,
    preload: tuple[str, ...] = (),
) -> gym.vector.VectorEnv:
    """One env per factory in `env_factories` (each env's own task in multi-task fine-tuning). `preload`: the
    env's worker modules (`EnvConfig.worker_modules`), imported once in the forkserver."""
    return make_vector_env(
        [ChunkEnvFactory(make_one, n_obs_steps, n_action_steps) for make_one in env_factories],
        n_envs=len(env_factories),
        use_async=use_async,
        preload=(__name__, *preload),
    )


@dataclass
class ChunkEnvFactory:
    """Picklable env factory for AsyncVectorEnv workers."""

    make_one: Callable[[], gym.Env]
    n_obs_steps: int
    n_action_steps: int

    def __call__(self) -> gym.Env:
        return ChunkEnv(self.make_one(), self.n_obs_steps, self.n_action_steps)
