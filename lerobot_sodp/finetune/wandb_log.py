"""Live logging of a fine-tune through LeRobot's own wandb logger, as lerobot-train does it.

Every metrics row goes to wandb at its env step: the evaluation columns under `eval/`, the rest under
`train/`. At each evaluation one deterministic episode of the first task is filmed in-process and sent as
the `eval/video` (LeRobot's logger has one video key), and each checkpoint is sent as a model artifact
(unless `--wandb.disable_artifact=true`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from lerobot_sodp.finetune.checkpoint import config_record

if TYPE_CHECKING:
    from lerobot_sodp.finetune.run import FinetuneRun

EVAL_PREFIX = "eval_"
VIDEOS_DIR = "eval_videos"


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

    def __init__(self, run: FinetuneRun):
        from lerobot.common.wandb_utils import WandBLogger

        # A run that starts over (--resume=true before any checkpoint) is a new wandb run.
        self.logger = WandBLogger(_LoggerView(run.cfg, resume=run.resumed_from is not None))
        self.videos_dir = run.output_dir / VIDEOS_DIR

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

    def log_eval_video(self, run: FinetuneRun, step: int) -> Path:
        """Film one deterministic episode of the first task and send it; returns the mp4."""
        from lerobot.utils.io_utils import write_video

        from lerobot_sodp.finetune.evaluation import EVAL_SEED_OFFSET

        self.videos_dir.mkdir(parents=True, exist_ok=True)
        path = self.videos_dir / f"eval_{step:09d}.mp4"
        frames = film_episode(run, run.tasks[0], seed=run.cfg.seed + EVAL_SEED_OFFSET)
        write_video(path, frames, fps=run.env_cfg.fps)
        self.logger.log_video(str(path), step, mode="eval")
        return path

    def log_checkpoint(self, checkpoint_dir: Path) -> None:
        self.logger.log_policy(Path(checkpoint_dir))

    def close(self) -> None:
        import wandb

        wandb.finish()


def make_sink(run: FinetuneRun) -> WandbSink | None:
    """The wandb sink of this run's main process when `--wandb.enable=true`, else None."""
    wb = run.cfg.wandb
    return WandbSink(run) if wb.enable and wb.project and run.procs.is_main else None


@torch.no_grad()
def film_episode(run: FinetuneRun, task: str, seed: int) -> list:
    """One episode of `task` in an in-process env, with the policy's own action queue (as lerobot-eval
    runs it), rendered at every env step."""
    env = run.env_cfg.make_single_env(task)
    try:
        run.policy.reset()
        obs, _ = env.reset(seed=seed)
        frames = [env.render()]
        for _ in range(run.env_cfg.episode_length):
            batch = run.adapter({k: v[None] for k, v in obs.items()})
            action = run.postprocessor(run.policy.select_action(batch))
            obs, _, terminated, truncated, _ = env.step(action[0].cpu().numpy())
            frames.append(env.render())
            if terminated or truncated:
                break
        return frames
    finally:
        env.close()
        run.policy.reset()
