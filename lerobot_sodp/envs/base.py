"""What lerobot-sodp-finetune and our lerobot-eval suites need of an env config, declared once.

An env config that subclasses `FinetuneEnvConfig` names its tasks, makes one un-vectorised env per task
(optionally running full-length episodes that do not stop at the first success, as fine-tuning does), says
how long its episodes are and which modules its worker processes import; lerobot-eval's vectorised envs
(`create_envs`) are made from those the same way for every config. The fine-tuner refuses any other
env config with a message naming what is missing, instead of probing attributes.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import ClassVar

import gymnasium as gym
from lerobot.envs.configs import EnvConfig


@dataclass
class FinetuneEnvConfig(EnvConfig, abc.ABC):
    # How many of each task's lerobot-eval envs render real frames for its videos (lerobot-eval films the
    # first 10 episodes of every task; the other envs return black frames without rendering). None = all.
    video_episodes: int | None = None
    # End the episode at the first success (lerobot-eval counts an episode as a success if any step is);
    # `make_single_env(terminate_on_success=False)` runs full-length episodes whatever this says.
    terminate_on_success: bool = True

    @property
    @abc.abstractmethod
    def episode_length(self) -> int:
        """Env steps of a full episode (the time limit); concrete configs declare it as a field."""

    @abc.abstractmethod
    def task_names(self) -> list[str]:
        """The task names `--env.task` stands for (one for fine-tuning)."""

    @abc.abstractmethod
    def make_single_env(
        self, task: str | None = None, *, terminate_on_success: bool | None = None
    ) -> gym.Env:
        """One env for `task`. `terminate_on_success` overrides the config's choice (None keeps it):
        fine-tuning runs full episodes, evaluation ends them at the first success."""

    # Modules an async env worker imports (preloaded once in the forkserver, shared by all workers).
    worker_modules: ClassVar[tuple[str, ...]] = ()

    def env_kwargs(self, terminate_on_success: bool | None = None) -> dict:
        """The env's constructor arguments (`gym_kwargs`), `terminate_on_success` overridden unless None."""
        kwargs = self.gym_kwargs
        if terminate_on_success is not None:
            kwargs["terminate_on_success"] = terminate_on_success
        return kwargs

    def create_envs(
        self, n_envs: int, use_async_envs: bool = False
    ) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        """{task_name: {0: VectorEnv}}, one group per task, as lerobot-eval expects for multi-task suites."""
        from lerobot_sodp.envs.vector import make_eval_envs

        return make_eval_envs(self, n_envs, use_async_envs)


def require_finetune_env(env_cfg: EnvConfig) -> FinetuneEnvConfig:
    """`env_cfg` itself, or a clear error for an env config that does not implement the contract."""
    if not isinstance(env_cfg, FinetuneEnvConfig):
        raise TypeError(
            f"--env.type={env_cfg.type} ({type(env_cfg).__name__}) cannot be fine-tuned on: "
            f"lerobot-sodp-finetune needs an env config that subclasses {FinetuneEnvConfig.__module__}."
            "FinetuneEnvConfig (task_names, make_single_env, episode_length, worker_modules), such as "
            "metaworld_state or adroit."
        )
    return env_cfg
