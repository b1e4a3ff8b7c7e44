"""What lerobot-sodp-finetune and our lerobot-eval suites need of an env config, declared once.

An env config that subclasses `FinetuneEnvConfig` names its tasks, makes one un-vectorised env per task
(optionally running full-length episodes that do not stop at the first success, as fine-tuning does), says
how long its episodes are and which modules its worker processes import. The fine-tuner refuses any other
env config with a message naming what is missing, instead of probing attributes.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import gymnasium as gym
from lerobot.envs.configs import EnvConfig


@dataclass
class FinetuneEnvConfig(EnvConfig, abc.ABC):
    # How many of each task's lerobot-eval envs render real frames for its videos (lerobot-eval films the
    # first 10 episodes of every task; the other envs return black frames without rendering). None = all.
    video_episodes: int | None = None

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

    @property
    def worker_modules(self) -> tuple[str, ...]:
        """Modules an async env worker imports (preloaded once in the forkserver, shared by all workers)."""
        return ()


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
