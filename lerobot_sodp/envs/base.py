"""What lerobot-sodp-finetune, our collectors and our lerobot-eval suites need of an env, declared once.

A `TaskSuite` names its tasks, makes one un-vectorised env per task (optionally running full-length
episodes that do not stop at the first success, as fine-tuning does), says how long its episodes are and
which modules its worker processes import. Our own env configs are task suites (`FinetuneEnvConfig`, whose
lerobot-eval vectorised envs, `create_envs`, are made from those the same way for every config); a LeRobot
env config we support (`--env.type=pusht`) is wrapped in one, so that its checkpoints' configs stay
LeRobot's and stock lerobot-eval runs them on LeRobot's own env. Any other env config is refused with a
message naming what is missing, instead of probing attributes.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import ClassVar

import gymnasium as gym
from lerobot.envs.configs import EnvConfig


class TaskSuite(abc.ABC):
    """The tasks of one env and how to make them; see the module docstring."""

    # Control frequency of the env (Hz): the fps of recorded datasets and videos.
    fps: int
    # How many of each task's evaluation envs render real frames for videos (None = all).
    video_episodes: int | None
    # End the episode at the first success unless `make_single_env` is told otherwise.
    terminate_on_success: bool

    @property
    @abc.abstractmethod
    def episode_length(self) -> int:
        """Env steps of a full episode (the time limit)."""

    @abc.abstractmethod
    def task_names(self) -> list[str]:
        """The task names `--env.task` stands for (one for fine-tuning)."""

    @abc.abstractmethod
    def make_single_env(
        self, task: str | None = None, *, terminate_on_success: bool | None = None
    ) -> gym.Env:
        """One env for `task`. `terminate_on_success` overrides the suite's choice (None keeps it):
        fine-tuning runs full episodes, evaluation ends them at the first success."""

    # Modules an async env worker imports (preloaded once in the forkserver, shared by all workers).
    worker_modules: ClassVar[tuple[str, ...]] = ()


@dataclass
class FinetuneEnvConfig(EnvConfig, TaskSuite):
    # How many of each task's lerobot-eval envs render real frames for its videos (lerobot-eval films the
    # first 10 episodes of every task; the other envs return black frames without rendering). None = all.
    video_episodes: int | None = None
    # End the episode at the first success (lerobot-eval counts an episode as a success if any step is);
    # `make_single_env(terminate_on_success=False)` runs full-length episodes whatever this says.
    terminate_on_success: bool = True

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


def task_suite(env_cfg: EnvConfig) -> TaskSuite:
    """The task suite of `env_cfg`: the config itself, LeRobot's PushT config wrapped, or a clear error for an
    env config that does not implement the contract."""
    if isinstance(env_cfg, TaskSuite):
        return env_cfg
    if env_cfg.type == "pusht":
        from lerobot_sodp.envs.pusht import PushtTasks

        return PushtTasks(env_cfg)
    raise TypeError(
        f"--env.type={env_cfg.type} ({type(env_cfg).__name__}) cannot be fine-tuned on: "
        f"lerobot-sodp-finetune needs an env config that subclasses {FinetuneEnvConfig.__module__}."
        "FinetuneEnvConfig (task_names, make_single_env, episode_length, worker_modules), such as "
        "metaworld_state or adroit, or LeRobot's pusht."
    )
