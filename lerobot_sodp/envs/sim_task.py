"""What our simulated task envs (state Meta-World, Adroit with point clouds) share, written once.

Both wrap a MuJoCo task env built lazily inside the worker process that steps it, keep its flat
observation as the state SAC acts on (`state_vector()`), clip actions to [-1, 1], end an episode at the
time limit (a truncation) or, with `terminate_on_success`, at the first success, and report LeRobot's
`info["is_success"]`. A subclass builds the simulator in `_ensure_env`, resets it in `reset` (then
`_start_episode`) and says what the policy observes in `_observation`.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces


def check_episode_length(
    episode_length: int, limit: int, name: str = "episode_length", why: str = ""
) -> None:
    """Episodes may be shorter than the simulator's own time limit `limit`, never longer."""
    if not 1 <= episode_length <= limit:
        raise ValueError(f"{name} must be in [1, {limit}]{why}; got {episode_length}")


class SimTaskEnv(gym.Env):
    """One task of a MuJoCo benchmark: the episode clock, the flat state and the shared `step`."""

    # Names the benchmark in an action-shape error.
    benchmark = "sim"

    def __init__(
        self,
        task: str,
        *,
        episode_length: int,
        max_episode_steps: int,
        terminate_on_success: bool,
        render_mode: str,
        action_dim: int,
        state_dim: int,
    ):
        super().__init__()
        check_episode_length(episode_length, max_episode_steps)
        self.task = task
        self.task_description = task
        self.render_mode = render_mode
        self.terminate_on_success = terminate_on_success
        self._max_episode_steps = episode_length
        self.action_space = spaces.Box(-1.0, 1.0, shape=(action_dim,), dtype=np.float32)
        # Built on first reset, inside the (possibly forkserver) worker: GL contexts do not survive pickling.
        self._env = None
        self._last_obs = np.zeros(state_dim, dtype=np.float32)
        self._steps = 0

    def _ensure_env(self) -> None:
        raise NotImplementedError

    def _observation(self) -> dict[str, np.ndarray]:
        raise NotImplementedError

    def state_vector(self) -> np.ndarray:
        """The simulator's full flat observation, as a state-based SAC agent sees it."""
        return self._last_obs.copy()

    def _start_episode(self, raw_obs) -> None:
        self._steps = 0
        self._last_obs = np.asarray(raw_obs, dtype=np.float32)

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict[str, Any]]:
        self._ensure_env()
        action = np.asarray(action, dtype=np.float32)
        if action.shape != self.action_space.shape:
            raise ValueError(
                f"{self.benchmark} action must have shape {self.action_space.shape}, got {action.shape}"
            )
        raw_obs, reward, _, _, info = self._env.step(np.clip(action, -1.0, 1.0))
        self._steps += 1
        self._last_obs = np.asarray(raw_obs, dtype=np.float32)
        success = bool(info.get("success", False))
        terminated = success and self.terminate_on_success
        truncated = self._steps >= self._max_episode_steps
        return (
            self._observation(),
            float(reward),
            terminated,
            truncated,
            {"is_success": success, "task": self.task},
        )
