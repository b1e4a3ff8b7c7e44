"""`lerobot-sodp-train`: `lerobot-train` with SODP's in-memory pre-training data path.

Takes exactly lerobot-train's flags and presets (`--config_path=policies/...json`, `--resume=true`, ...)
and runs LeRobot's own training script; only the dataset (FastLeRobotDataset, batched gathers from whole
columns) and the sampler (the same order, vectorised) differ, see `lerobot_sodp.data.loading.training`.
Datasets with camera or language features train through LeRobotDataset unchanged. Under accelerate:
`accelerate launch -m lerobot_sodp.scripts.train ...`.

Around LeRobot's script, for a user at a terminal: a bad flag or value, an existing output folder or a
missing local dataset ends in one line naming the fix (`--debug` keeps the traceback), and when
`--log_freq` is not given the loss is logged at least every twentieth of the run.
"""

import logging
import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from lerobot.configs import parser
from lerobot.configs.train import TrainPipelineConfig

from lerobot_sodp.cli_errors import UsageError, one_line_errors, take_debug_flag
from lerobot_sodp.data.loading.training import fast_pretrain_data
from lerobot_sodp.data.local import require_local_dataset
from lerobot_sodp.progress import interactive
from lerobot_sodp.scripts._help import help_requested, print_help

PROG = "lerobot-sodp-train"

HELP = """\
usage: lerobot-sodp-train --config_path=policies/PRESET.json --dataset.repo_id=local/NAME --dataset.root=DIR
                          --output_dir=DIR [flags]

lerobot-train with SODP's in-memory data path: the same flags, presets, checkpoints and --resume=true.

The flags a pre-training run needs:
  --config_path=policies/sodp_metaworld_state.json  a preset (run from the repository root), or
  --policy.type=sodp               no preset (then also --policy.push_to_hub=false and a --batch_size)
  --dataset.repo_id=local/NAME     the dataset id lerobot-sodp-convert / -collect wrote (--repo_id)
  --dataset.root=DIR               its folder (--root)
  --policy.device=cpu|cuda         where the planner trains
  --steps=N  --batch_size=N        the budget (the preset: 100000 steps of 256)
  --output_dir=DIR                 checkpoints/ and logs (must not exist unless --resume=true)
  --log_freq=N                     loss every N steps (default: at least every twentieth of --steps)
  --debug                          keep the traceback of a usage error

The policy's flags (--policy.*, SODPConfig's fields): lerobot-sodp-train --policy.type=sodp --help
"""
LOG_LINES_PER_RUN = 20

logger = logging.getLogger("lerobot_sodp.train")


def given(flag: str, argv: list[str]) -> bool:
    return any(arg == flag or arg.startswith(f"{flag}=") for arg in argv)


def default_log_freq(steps: int, log_freq: int) -> int:
    """LeRobot's (or the preset's) log_freq, lowered so that a short run still logs its loss
    `LOG_LINES_PER_RUN` times."""
    return max(1, min(log_freq, steps // LOG_LINES_PER_RUN)) if log_freq > 0 else log_freq


def usage_error(err: Exception) -> UsageError:
    """LeRobot's validation message, with the flag that fixes it where LeRobot's message does not name it."""
    message = " ".join(str(err).split())
    if "push the model to the hub" in message:
        message += (
            " Pass --policy.push_to_hub=false to keep the checkpoint local, or --policy.repo_id=<user>/<name>"
            " to push it."
        )
    elif isinstance(err, FileExistsError):
        message += " Pass --resume=true to continue that run, or another --output_dir."
    return UsageError(message)


@contextmanager
def checked_validation(argv: list[str]) -> Iterator[None]:
    """`TrainPipelineConfig.validate`, as lerobot-train calls it, with its errors as UsageErrors, the local
    dataset checked before LeRobot would look it up on the Hub, and the loss logged often enough."""
    original = TrainPipelineConfig.validate

    def validate(cfg: TrainPipelineConfig) -> None:
        try:
            original(cfg)
        except (ValueError, FileExistsError) as err:
            raise usage_error(err) from err
        require_local_dataset(cfg.dataset.root, str(cfg.dataset.repo_id))
        if not given("--log_freq", argv):
            freq = default_log_freq(cfg.steps, cfg.log_freq)
            if freq != cfg.log_freq:
                logger.info(f"log_freq {cfg.log_freq} -> {freq}: the loss every {freq} of {cfg.steps} steps")
                cfg.log_freq = freq

    TrainPipelineConfig.validate = validate
    try:
        yield
    finally:
        TrainPipelineConfig.validate = original


@contextmanager
def plain_lines_when_logged(lerobot_train) -> Iterator[None]:
    """Without a terminal, LeRobot's training bar is off: its carriage-return redraws would interleave with
    the loss lines, which are then the log's progress."""
    if interactive():
        yield
        return
    saved = lerobot_train.tqdm
    lerobot_train.tqdm = lambda *args, **kwargs: saved(*args, **{**kwargs, "disable": True})
    try:
        yield
    finally:
        lerobot_train.tqdm = saved


@parser.wrap()
def _parse(cfg: TrainPipelineConfig) -> TrainPipelineConfig:
    return cfg


def main() -> None:
    from lerobot.scripts import lerobot_train
    from lerobot.utils.import_utils import register_third_party_plugins

    take_debug_flag(sys.argv)
    register_third_party_plugins()
    if help_requested(sys.argv):
        print_help(HELP, _parse)
    with one_line_errors(PROG, config_errors=True):
        cfg = _parse()
    with (
        one_line_errors(PROG),
        checked_validation(sys.argv[1:]),
        fast_pretrain_data(),
        plain_lines_when_logged(lerobot_train),
    ):
        lerobot_train.train(cfg)
    last = Path(cfg.output_dir) / "checkpoints" / "last" / "pretrained_model"
    if os.environ.get("RANK", "0") == "0" and last.is_dir():
        logger.info(f"Wrote {cfg.steps} training steps to {cfg.output_dir}; checkpoint: --policy.path={last}")


if __name__ == "__main__":
    main()
