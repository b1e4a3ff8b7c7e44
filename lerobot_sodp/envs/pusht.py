"""LeRobot's own PushT (`--env.type=pusht`, gym-pusht) as a task suite of the fine-tuner and the collectors.

The config stays LeRobot's `PushtEnv`, so a fine-tuned checkpoint's config names `pusht` and stock
lerobot-eval scores it on LeRobot's own env. `PushtTasks` makes the same gym-pusht env (same id, same
constructor arguments, same time limit) with two things our loops need: observations as float32, and
episodes that run on past a success when fine-tuning asks for full-length ones. Only the state mode
(`--env.obs_type=environment_state_agent_pos`: 16 T keypoints and the 2-d agent position) is accepted:
pixels would make every rollout render.
"""

from __future__ import annotations

import os
import warnings
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from lerobot_sodp.envs.base import TaskSuite

STATE_OBS_TYPE = "environment_state_agent_pos"
# Where every episode's T must go (gym-pusht's fixed goal pose: x, y, angle).
GOAL_POSE = (256.0, 256.0, np.pi / 4)


class PushtTaskEnv(gym.Wrapper):
    """gym-pusht's env with float32 observations, `state_vector()` and an optional run past success."""

    def __init__(self, env: gym.Env, episode_length: int, terminate_on_success: bool):
        super().__init__(env)
        self.terminate_on_success = terminate_on_success
        self._max_episode_steps = episode_length
        self.task = self.task_description = "PushT-v0"
        self.render_size = int(env.unwrapped.visualization_width)
        self.observation_space = spaces.Dict(
            {
                key: spaces.Box(space.low.astype(np.float32), space.high.astype(np.float32), dtype=np.float32)
                for key, space in env.observation_space.spaces.items()
            }
        )

    @staticmethod
    def _float32(obs: dict) -> dict[str, np.ndarray]:
        return {key: np.asarray(value, dtype=np.float32) for key, value in obs.items()}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        return self._float32(obs), info

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict[str, Any]]:
        # the action as given: gym-pusht's PD control computes in its dtype, as it does under lerobot-eval
        obs, reward, terminated, truncated, info = self.env.step(action)
        # gym-pusht terminates at the first success; full-length episodes keep pushing (its reward, the
        # coverage, keeps counting), and success stays reported through info
        terminated = bool(terminated) and self.terminate_on_success
        return self._float32(obs), float(reward), terminated, bool(truncated), info

    def state_vector(self) -> np.ndarray:
        """[agent x, agent y, block x, block y, block angle]: what a scripted pusher plans from."""
        pusht = self.env.unwrapped
        agent, block = pusht.agent.position, pusht.block.position
        return np.array([agent[0], agent[1], block[0], block[1], pusht.block.angle], dtype=np.float64)


class PushtTasks(TaskSuite):
    """The task suite of LeRobot's `PushtEnv` config: one task, PushT-v0."""

    worker_modules: ClassVar[tuple[str, ...]] = (__name__, "gym_pusht", "pymunk", "shapely", "pygame")

    def __init__(self, config):
        if config.obs_type != STATE_OBS_TYPE:
            raise ValueError(
                f"--env.type=pusht with --env.obs_type={config.obs_type}: lerobot-sodp runs PushT from state "
                f"only; give --env.obs_type={STATE_OBS_TYPE} (observation.environment_state: the T's 16 "
                "keypoint coordinates, observation.state: the agent's position)."
            )
        self.config = config
        self.fps = config.fps
        self.video_episodes = None
        self.terminate_on_success = True  # gym-pusht's own rule, which lerobot-eval runs

    @property
    def episode_length(self) -> int:
        return int(self.config.episode_length)

    def task_names(self) -> list[str]:
        return [self.config.task]

    def make_single_env(
        self, task: str | None = None, *, terminate_on_success: bool | None = None
    ) -> gym.Env:
        if task not in (None, self.config.task):
            raise ValueError(f"--env.type=pusht has one task, {self.config.task}; got {task!r}")
        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
        with warnings.catch_warnings():  # pygame's own import of pkg_resources, nothing of ours
            warnings.filterwarnings("ignore", message="pkg_resources is deprecated", category=UserWarning)
            import gym_pusht.envs  # noqa: F401  (registers the gym id; loads the env, pygame with it)

        cfg = self.config
        env = gym.make(cfg.gym_id, disable_env_checker=cfg.disable_env_checker, **cfg.gym_kwargs)
        stop = self.terminate_on_success if terminate_on_success is None else terminate_on_success
        return PushtTaskEnv(env, self.episode_length, stop)
