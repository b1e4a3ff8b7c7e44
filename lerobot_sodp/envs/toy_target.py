"""`--env.type=sodp_toy_target`: a tiny env for testing the fine-tuner end to end in seconds.

Reward = minus the distance of the action to a hidden target; a step succeeds when that distance is below
`success_distance`. Observations are Gaussian noise (`agent_pos`), so only the action matters. `crash_at_step`
makes a worker process die once (guarded by `crash_marker`), to test that crashed workers are restarted.
Several tasks (`--env.task=toy@0.5,toy@-0.5`) differ in their target: `<label>@<target>` sets it.
`env_state_dim > 0` adds an `environment_state` observation of noise too (a LeRobot DiffusionPolicy needs
one); `create_envs` makes lerobot-eval's envs where the config is registered (the tests import this module).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig

from lerobot_sodp.constants import ACTION, OBS_ENV_STATE, OBS_STATE
from lerobot_sodp.envs.base import FinetuneEnvConfig


class ToyTargetEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        obs_dim: int = 39,
        action_dim: int = 4,
        target: float = 0.5,
        success_distance: float = 0.5,
        episode_length: int = 16,
        terminate_on_success: bool = True,
        crash_at_step: int | None = None,
        crash_marker: str | None = None,
        env_state_dim: int = 0,
    ):
        dims = {"agent_pos": obs_dim, **({"environment_state": env_state_dim} if env_state_dim else {})}
        self.observation_space = spaces.Dict(
            {k: spaces.Box(-np.inf, np.inf, shape=(d,), dtype=np.float32) for k, d in dims.items()}
        )
        self.action_space = spaces.Box(-1.0, 1.0, shape=(action_dim,), dtype=np.float32)
        self.target = np.full(action_dim, target, dtype=np.float32)
        self.success_distance = success_distance
        self.terminate_on_success = terminate_on_success
        self._max_episode_steps = episode_length
        self.crash_at_step, self.crash_marker = crash_at_step, crash_marker
        self._steps, self._total_steps = 0, 0
        self._rng = np.random.default_rng(0)

    def _obs(self) -> dict:
        return {
            k: self._rng.normal(size=space.shape).astype(np.float32)
            for k, space in self.observation_space.spaces.items()
        }

    def state_vector(self) -> np.ndarray:
        return self._obs()["agent_pos"]

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._steps = 0
        return self._obs(), {"is_success": False}

    def step(self, action):
        self._steps += 1
        self._total_steps += 1
        if self.crash_at_step is not None and self._total_steps == self.crash_at_step:
            marker = Path(self.crash_marker) if self.crash_marker else None
            if marker is not None and not marker.exists():
                marker.write_text("crashed once\n")
                os._exit(17)  # the worker process dies without a word, as a segfaulting simulator would
        distance = float(np.linalg.norm(np.asarray(action, dtype=np.float32) - self.target))
        success = distance < self.success_distance
        truncated = self._steps >= self._max_episode_steps
        terminated = success and self.terminate_on_success
        return self._obs(), -distance, terminated, truncated, {"is_success": success}

    def render(self) -> np.ndarray:
        return np.zeros((8, 8, 3), dtype=np.uint8)


def _make_toy(kwargs: dict) -> ToyTargetEnv:
    return ToyTargetEnv(**kwargs)


@EnvConfig.register_subclass("sodp_toy_target")
@dataclass
class ToyTargetEnvConfig(FinetuneEnvConfig):
    # A label, or a comma list of them for multi-task runs; `<label>@<x>` gives that task the target x.
    task: str = "toy"
    fps: int = 10
    # Observation and action sizes (match the pre-trained checkpoint).
    obs_dim: int = 39
    action_dim: int = 4
    # Every coordinate of the hidden target action (in env units).
    target: float = 0.5
    # A step succeeds when ||a - target|| is below this.
    success_distance: float = 0.5
    # Steps per episode.
    episode_length: int = 16
    # Kill the worker process at this env step, once (needs crash_marker); None = never.
    crash_at_step: int | None = None
    # File created by the first crash, so that the restarted worker does not crash again.
    crash_marker: str | None = None
    # Width of an `environment_state` observation (noise, like agent_pos); 0 = none.
    env_state_dim: int = 0
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(
        default_factory=lambda: {ACTION: ACTION, "agent_pos": OBS_STATE, "environment_state": OBS_ENV_STATE}
    )

    def __post_init__(self) -> None:
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(self.action_dim,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(self.obs_dim,)),
        }
        if self.env_state_dim:
            shape = (self.env_state_dim,)
            self.features["environment_state"] = PolicyFeature(type=FeatureType.ENV, shape=shape)

    @property
    def gym_kwargs(self) -> dict:
        return {
            "obs_dim": self.obs_dim,
            "action_dim": self.action_dim,
            "target": self.target,
            "success_distance": self.success_distance,
            "episode_length": self.episode_length,
            "terminate_on_success": self.terminate_on_success,
            "crash_at_step": self.crash_at_step,
            "crash_marker": self.crash_marker,
            "env_state_dim": self.env_state_dim,
        }

    def task_names(self) -> list[str]:
        names = [t.strip() for t in self.task.split(",") if t.strip()]
        for name in names:
            if "@" in name:
                try:
                    float(name.split("@", 1)[1])
                except ValueError:
                    raise ValueError(f"--env.task: '{name}' is not <label>@<target number>") from None
        return names

    def make_single_env(
        self, task: str | None = None, *, terminate_on_success: bool | None = None
    ) -> gym.Env:
        kwargs = self.env_kwargs(terminate_on_success)
        if task is not None and "@" in task:
            kwargs["target"] = float(task.split("@", 1)[1])
        return ToyTargetEnv(**kwargs)
