"""LeRobot's training script with SODP's data path: the dataset class and the sampler, nothing else.

`lerobot_train.train` builds its datasets through `lerobot.datasets.factory` (`make_dataset` /
`make_train_eval_datasets`, which call the name `LeRobotDataset` of that module) and its sampler through the
name `EpisodeAwareSampler` of `lerobot.scripts.lerobot_train`. Inside `fast_pretrain_data()` those two names
are `make_pretrain_dataset` (a FastLeRobotDataset, or LeRobotDataset itself for what the fast path does not
serve) and `FastEpisodeAwareSampler` (the same order, vectorised); LeRobot's files are untouched, and so is
everything else the script does: config parsing and presets, the train/eval split, processors, accelerate,
the loop, checkpoints, resume, logging and wandb.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def fast_pretrain_data() -> Iterator[None]:
    from lerobot.datasets import factory
    from lerobot.scripts import lerobot_train

    from lerobot_sodp.data.loading.dataset import make_pretrain_dataset
    from lerobot_sodp.data.loading.sampler import FastEpisodeAwareSampler

    saved = factory.LeRobotDataset, lerobot_train.EpisodeAwareSampler
    factory.LeRobotDataset = make_pretrain_dataset
    lerobot_train.EpisodeAwareSampler = FastEpisodeAwareSampler
    try:
        yield
    finally:
        factory.LeRobotDataset, lerobot_train.EpisodeAwareSampler = saved
