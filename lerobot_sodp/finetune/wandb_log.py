"""Live logging of a fine-tune through LeRobot's own wandb logger, as lerobot-train does it.

Every metrics row goes to wandb at its env step: the evaluation columns under `eval/`, the rest under
`train/`. At each evaluation the first deterministic evaluation episode of the first task is filmed
in-process (`film_episode`, through the evaluations' own episode loop) and sent as the `eval/video`
(LeRobot's logger has one video key), and each checkpoint is sent as a model artifact (unless
`--wandb.disable_artifact=true`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import torch

from lerobot_sodp.envs.base import TaskSuite
from lerobot_sodp.envs.chunk_env import make_chunk_vector_env
from lerobot_sodp.envs.split_calls import SplitVectorEnv
from lerobot_sodp.finetune.checkpoint import config_record
from lerobot_sodp.finetune.evaluation import play_round
from lerobot_sodp.finetune.paths import VIDEOS_DIR, eval_video_file
from lerobot_sodp.policy_inputs import ObservationAdapter

EVAL_PREFIX = "eval_"


@dataclass
class _LoggerView:
    """The fields of a TrainPipelineConfig that LeRobot's `WandBLogger` reads, taken from our config."""

    cfg: object
    resume: bool

    def __getattr__(self, name: str):
        return getattr(self.cfg, name)

    @property
    def dataset(self):  # fine-tuning reads no dataset; the tags say so
        return None

    @property
    def is_reward_model_training(self) -> bool:
        return False

    def to_dict(self) -> dict:
        return config_record(self.cfg)


class WandbSink:
    """Sends a fine-tune's rows, evaluation videos and checkpoints to wandb (main process only)."""

    def __init__(self, cfg, output_dir: Path, resumed: bool):
        from lerobot.common.wandb_utils import WandBLogger

        # A run that starts over (--resume=true before any checkpoint) is a new wandb run.
        self.logger = WandBLogger(_LoggerView(cfg, resume=resumed))
        self.videos_dir = Path(output_dir) / VIDEOS_DIR

    def log_row(self, row: dict, step: int) -> None:
        train, evaluation = {}, {}
        for key, value in row.items():
            if isinstance(value, float) and math.isnan(value):
                continue
            if key.startswith(EVAL_PREFIX):
                evaluation[key.removeprefix(EVAL_PREFIX)] = value
            else:
                train[key] = value
        self.logger.log_dict(train, step=step, mode="train")
        if evaluation:
            self.logger.log_dict(evaluation, step=step, mode="eval")

    def log_eval_video(self, frames: list, fps: int, step: int) -> Path:
        """Write a filmed episode (`film_episode`) and send it; returns the mp4."""
        from lerobot.utils.io_utils import write_video

        self.videos_dir.mkdir(parents=True, exist_ok=True)
        path = self.videos_dir / eval_video_file(step)
        write_video(path, frames, fps=fps)
        self.logger.log_video(str(path), step, mode="eval")
        return path

    def log_checkpoint(self, checkpoint_dir: Path) -> None:
        self.logger.log_policy(Path(checkpoint_dir))

    def close(self) -> None:
        import wandb

        wandb.finish()


def make_sink(cfg, output_dir: Path, resumed: bool, is_main: bool) -> WandbSink | None:
    """The wandb sink of this run's main process when `--wandb.enable=true`, else None."""
    wb = cfg.wandb
    return WandbSink(cfg, output_dir, resumed) if wb.enable and wb.project and is_main else None


class FrameRecorder(gym.Wrapper):
    """Renders after every reset and env step: `episodes[i]` holds the frames of the i-th episode."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.episodes: list[list] = []

    def reset(self, **kwargs):
        out = self.env.reset(**kwargs)
        self.episodes.append([self.env.render()])
        return out

    def step(self, action):
        out = self.env.step(action)
        self.episodes[-1].append(self.env.render())
        return out


@torch.no_grad()
def film_episode(
    env_cfg: TaskSuite, task: str, policy, adapter: ObservationAdapter, postprocessor, seed: int
) -> list:
    """One deterministic episode of `task` played as the evaluations play theirs (`play_round`: env seed
    `seed`, the chunks' noise from a generator seeded with it), in an in-process env rendered at every env
    step. It draws nothing from the global RNG, so filming leaves the run's numbers as they are."""
    recorders: list[FrameRecorder] = []

    def make_recorded() -> gym.Env:
        recorders.append(FrameRecorder(env_cfg.make_single_env(task)))
        return recorders[-1]

    cfg = policy.config
    vec = SplitVectorEnv(make_chunk_vector_env([make_recorded], cfg.n_obs_steps, cfg.n_action_steps, False))
    try:
        play_round(vec, policy, adapter, postprocessor, seed, timeout=None)
    finally:
        vec.close()
        policy.reset()
    return recorders[0].episodes[0]
