"""The names of a fine-tune's files and folders, in one place: the run folder (metrics.csv, the learning
curve, the evaluation videos) and the checkpoint layout (lerobot-train's, written by `checkpoint.py`).

Path arithmetic only, so that the config can name a checkpoint's folders without importing the checkpoint
writer (torch, safetensors).
"""

from __future__ import annotations

from pathlib import Path

from lerobot.utils.constants import (
    CHECKPOINTS_DIR,
    LAST_CHECKPOINT_LINK,
    PRETRAINED_MODEL_DIR,
    TRAINING_STATE_DIR,
)

# ---- the run folder
METRICS_CSV = "metrics.csv"
LEARNING_CURVE = "learning_curve.png"
VIDEOS_DIR = "eval_videos"

# ---- inside a checkpoint
FINETUNE_CONFIG = "finetune_config.json"  # in pretrained_model/: the run's CLI config
FROZEN_MODEL = "frozen_model.safetensors"  # in training_state/: the pre-trained copy
CRITIC = "critic.safetensors"  # in training_state/: the GAE critic


def rank_state_file(rank: int) -> str:
    """One process's counters, target buffer, reward scale and RNG, in training_state/."""
    return f"finetune_state_rank{rank}.pt"


def eval_video_file(step: int) -> str:
    return f"eval_{step:09d}.mp4"


def checkpoints_dir(output_dir: Path) -> Path:
    return Path(output_dir) / CHECKPOINTS_DIR


def last_checkpoint_dir(output_dir: Path) -> Path:
    return checkpoints_dir(output_dir) / LAST_CHECKPOINT_LINK


def pretrained_dir(checkpoint_dir: Path) -> Path:
    return Path(checkpoint_dir) / PRETRAINED_MODEL_DIR


def training_state_dir(checkpoint_dir: Path) -> Path:
    return Path(checkpoint_dir) / TRAINING_STATE_DIR
