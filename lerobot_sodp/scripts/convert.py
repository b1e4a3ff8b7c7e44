"""`lerobot-sodp-convert`: replay buffers (MTDiff folders, flat npz, SB3 pickles, DP3 zarr) -> LeRobotDataset.

Examples:
    lerobot-sodp-convert --format=mtdiff --input=data/metaworld_mt50_sub_optimal --select=first:0.5 \
        --repo_id=local/mt50_sub_optimal --root=outputs/datasets/mt50_sub_optimal
    lerobot-sodp-convert --format=flat --input=outputs/sac_buffers --repo_id=local/mt10_sac --root=...
    lerobot-sodp-convert --format=sb3 --input=buffer.pkl --trust_pickle=true --task=reach-v3 --root=...

Every bad input stops the conversion with a message naming the file and key, and nothing is written:
the dataset is built in a temporary sibling folder and moved to `--root` only when complete.
"""

import datetime
import logging
import os
import sys
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import draccus
from lerobot.utils.utils import init_logging

from lerobot_sodp.cli_errors import one_line_errors, take_debug_flag
from lerobot_sodp.data.sources.formats import READERS, Source, get_reader
from lerobot_sodp.data.sources.select import parse_selection, select_episodes
from lerobot_sodp.data.sources.split_state import split_state
from lerobot_sodp.data.writing.output import DatasetOutputConfig, dataset_summary
from lerobot_sodp.data.writing.writer import Episode
from lerobot_sodp.scripts._help import help_requested, print_help

logger = logging.getLogger("lerobot_sodp.convert")


@dataclass
class ConvertConfig(DatasetOutputConfig):
    # Source layout: mtdiff (DIR/<task>/<i>.npz), flat (<task>.npz buffers), sb3 (SB3 replay-buffer pickle),
    # dp3_zarr (DP3 point-cloud zarr). New formats register in lerobot_sodp/data/sources/formats.py.
    format: str = "mtdiff"
    # Input folder or file (mtdiff: DIR; flat: a <task>.npz or a folder of them; sb3: the .pkl;
    # dp3_zarr: the .zarr).
    input: str = ""
    # Per task, which whole episodes to keep: all, first:F or last:F (F in (0,1] of that task's transitions,
    # rounded down, at least one episode), or first_episodes:N. SODP pre-trains on first:0.5 (of an MTDiff
    # release: first_episodes:1000).
    select: str = "all"
    # Comma list of source task names to convert (mtdiff folders / flat buffer files); empty = all of them.
    tasks: str = ""
    # Task name for a single-file input (flat file, sb3 pickle, dp3_zarr); default: the file name
    # without its suffix.
    task: str = ""
    # Expected observation width (Meta-World: 39); unset = 39 for mtdiff (Meta-World's layout), else taken
    # from the first episode, then enforced.
    obs_dim: int | None = None
    # Expected action width (Meta-World: 4, Adroit door 28 / hammer 26 / pen 24); unset = 4 for mtdiff, the
    # task's width for dp3_zarr Adroit stores, else taken from the first episode, then enforced.
    action_dim: int | None = None
    # dp3_zarr: point-cloud columns to keep, 3 (xyz) or 6 (xyz + rgb).
    point_dim: int = 3
    # sb3: allow unpickling the buffer (numpy arrays and SB3/gymnasium/torch objects only, other globals are
    # refused; still, only for files you trust).
    trust_pickle: bool = False
    # Frames per second written to the dataset; unset = the format's own rate (Meta-World 80, Adroit 100).
    fps: int | None = None
    # Write a Meta-World state (39) as the hand (observation.state, 4) and the objects and goal
    # (observation.environment_state, 35): what a LeRobot DiffusionPolicy needs, and what
    # --env.split_state=true gives it at run time.
    split_state: bool = False

    def __post_init__(self) -> None:
        if self.format not in READERS:
            raise ValueError(f"--format={self.format!r} is not one of {sorted(READERS)}")
        if not self.input:
            raise ValueError("--input is required: the source folder or file to convert")
        if self.point_dim not in (3, 6):
            raise ValueError(f"--point_dim must be 3 (xyz) or 6 (xyz+rgb), got {self.point_dim}")
        parse_selection(self.select)  # fail on a bad --select before reading anything


def selected_episodes(source: Source, select: str) -> tuple[list[list[int]], dict]:
    """Per task, the episode indices `select` keeps, plus per-task counts for the provenance record."""
    selection = parse_selection(select)
    picks, counts = [], {}
    for task in source.tasks:
        idx = select_episodes(task.lengths, selection)
        picks.append(idx)
        counts[task.name] = {
            "origin": task.origin,
            "source_episodes": len(task.lengths),
            "source_transitions": int(sum(task.lengths)),
            "episodes": len(idx),
            "transitions": int(sum(task.lengths[i] for i in idx)),
            "episode_range": [idx[0], idx[-1]] if idx else None,
        }
    return picks, counts


def iter_episodes(source: Source, picks: list[list[int]]) -> Iterator[Episode]:
    """Episodes in task order then buffer order; a task's loader is released once its episodes are out."""
    for task, idx in zip(source.tasks, picks):
        for i in idx:
            yield Episode(frames=task.load(i), task=task.name)
        task.load = None  # drop the task's cached buffer before loading the next one


def convert(cfg: ConvertConfig) -> Path:
    """Run one conversion; return the dataset root."""
    root = cfg.refuse_existing_root()
    source = get_reader(cfg.format)(cfg)
    if cfg.split_state:
        source = split_state(source, origin=cfg.input)
    picks, counts = selected_episodes(source, cfg.select)
    provenance = {
        "tool": "lerobot-sodp-convert",
        "format": cfg.format,
        "input": os.path.abspath(cfg.input),
        "selection": cfg.select,
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "episodes": sum(c["episodes"] for c in counts.values()),
        "transitions": sum(c["transitions"] for c in counts.values()),
        "tasks": counts,
        **source.provenance,
    }
    cfg.write(
        iter_episodes(source, picks),
        fps=source.fps,
        features=source.features,
        provenance=provenance,
        show_progress=cfg.progress,
        total=provenance["episodes"],
    )
    return root


PROG = "lerobot-sodp-convert"

HELP = """\
usage: lerobot-sodp-convert --format=FORMAT --input=PATH --repo_id=local/NAME --root=DIR [flags]

Replay buffers in other projects' layouts -> a LeRobotDataset v3 that lerobot-sodp-train reads.

The flags a conversion needs:
  --format=mtdiff|flat|sb3|dp3_zarr  the source layout (flat: what lerobot-sodp-collect --behavior=sac writes)
  --input=PATH                     the source folder or file
  --select=all|first:F|last:F      whole episodes from the start (end) of each task's buffer, F of it
  --select=first_episodes:N        the first N episodes of each task (MTDiff's sub-optimal split: 1000)
  --repo_id=local/NAME             the dataset id (--dataset.repo_id of the training run)
  --root=DIR                       the dataset folder (--dataset.root of the training run)
  --split_state=true               Meta-World state as observation.state (hand, 4) and
                                   observation.environment_state (35), as a LeRobot DiffusionPolicy needs
  --overwrite=true                 replace an existing --root
  --debug                          keep the traceback of a usage error
"""


@draccus.wrap()
def _parse(cfg: ConvertConfig) -> ConvertConfig:
    return cfg


def main() -> None:
    take_debug_flag(sys.argv)
    if help_requested(sys.argv):
        print_help(HELP, _parse)
    init_logging()
    with one_line_errors(PROG, config_errors=True):
        cfg = _parse()
    logger.info(f"Converting with {asdict(cfg)}")
    # Everything convert raises on bad input (a SourceError names the file, key and expected shape) is
    # about the input the user gave.
    with one_line_errors(PROG, config_errors=True):
        root = convert(cfg)
    logger.info(dataset_summary(root, cfg.repo_id))


if __name__ == "__main__":
    main()
