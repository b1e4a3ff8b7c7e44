"""Checkpoints in lerobot-train's layout, so that `lerobot-eval --policy.path=.../pretrained_model` loads
them:

    checkpoints/<env_steps>/
        pretrained_model/   config.json, model.safetensors, policy_{pre,post}processor*.{json,safetensors},
                            finetune_config.json (this run's CLI config)
        training_state/     training_step.json, rng_state.safetensors, planner/ and critic/ (gae) with
                            optimizer_*.{json,safetensors} (LeRobot's own writers), frozen_model.safetensors
                            (the pre-trained copy), critic.safetensors (gae), finetune_state_rank<r>.pt
                            (run counters, target buffer, reward scale, per-process RNG)
    checkpoints/last -> <env_steps>

The run folder beside them holds metrics.csv and learning_curve.png (the names: `paths.py`). `resume_point`
decides where a run starts (the checkpoint it continues, or nothing); `save_checkpoint` (with every
process's `rank_state`) writes a run's whole state and `restore_state` reads it back.

A checkpoint is written to a hidden staging sibling (`.<step>.tmp-<pid>-<id>`, as every writer here:
`lerobot_sodp.data.writing.staging`) and renamed into place, and refused if any weight is not finite, so a
NaN never reaches a checkpoint; `last` is swapped with one atomic rename (LeRobot's `update_last_checkpoint`
unlinks it first), so a kill at any moment leaves `last` on a complete checkpoint. A step already saved is
never replaced or deleted; the next save removes what killed saves left.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from pathlib import Path

import draccus
import torch
from lerobot.common.train_utils import get_step_checkpoint_dir, save_training_state
from lerobot.optim import load_optimizer_state
from lerobot.utils.constants import LAST_CHECKPOINT_LINK
from lerobot.utils.random_utils import get_rng_state, set_rng_state
from safetensors.torch import load_file, save_file

from lerobot_sodp.data.writing.staging import remove_stale_staging_in, staging_dir
from lerobot_sodp.finetune.counters import RunCounters
from lerobot_sodp.finetune.paths import (
    CRITIC,
    FINETUNE_CONFIG,
    FROZEN_MODEL,
    METRICS_CSV,
    checkpoints_dir,
    last_checkpoint_dir,
    pretrained_dir,
    rank_state_file,
    training_state_dir,
)
from lerobot_sodp.outputs import refuse_existing

logger = logging.getLogger(__name__)


def resume_point(output_dir: Path, resume: bool) -> Path | None:
    """The checkpoint this run continues from (`checkpoints/last`, resolved), or None for a run that starts
    from the pre-trained planner.

    `--resume=true` on a run stopped (or killed) before its first checkpoint starts it over: its folder is
    missing, empty, or holds only our metrics.csv. Any other folder without `last`, and a non-empty folder
    without `--resume=true`, is refused: nothing is overwritten. The answer depends on the folder alone, so
    every process of a distributed run reaches the same one.
    """
    out = Path(output_dir)
    last = last_checkpoint_dir(out)
    if resume:
        if last.exists():
            return last.resolve()
        empty = not out.exists() or not any(out.iterdir())
        ours = (out / METRICS_CSV).is_file() and not any(checkpoints_dir(out).glob("[0-9]*"))
        if not (empty or ours):
            raise FileNotFoundError(f"--resume=true but {out}/checkpoints/last does not exist.")
        logger.warning(f"--resume=true: {out} has no checkpoint yet; the run starts from the beginning.")
        return None
    refuse_existing(out, label="--output_dir=", flag="--resume=true", to="continue that run",
                    alternative="choose a new folder", empty_dir_ok=True)  # fmt: skip
    return None


def check_start(cfg) -> Path | None:
    """Validate the config and judge the run folder, once per process: the checkpoint to resume, or None."""
    cfg.validate()
    return resume_point(cfg.output_dir, cfg.resume)


def point_last_at(checkpoint_dir: Path) -> None:
    """`checkpoints/last -> <checkpoint_dir>` in one rename: at no moment is there no `last`."""
    link = checkpoint_dir.parent / f".{LAST_CHECKPOINT_LINK}.tmp"
    if link.is_symlink() or link.exists():
        link.unlink()
    link.symlink_to(checkpoint_dir.name)
    os.replace(link, checkpoint_dir.parent / LAST_CHECKPOINT_LINK)


def assert_finite(module: torch.nn.Module, what: str) -> None:
    for name, p in module.state_dict().items():
        if p.is_floating_point() and not torch.isfinite(p).all():
            raise RuntimeError(f"refusing to checkpoint: {what} weight '{name}' holds NaN/inf")


def config_record(cfg) -> dict:
    """The config as draccus encodes it (what `--config_path` and resume read back); a config draccus cannot
    encode still gets a readable record."""
    try:
        # draccus encodes some values (bytes) that JSON cannot hold: the round-trip puts those on the fallback
        return json.loads(json.dumps(draccus.encode(cfg)))
    except Exception:  # noqa: BLE001 - the fallback is only a record, never read back by draccus
        from dataclasses import asdict

        return json.loads(json.dumps(asdict(cfg), default=str))


def save_config(cfg, path: Path) -> None:
    path.write_text(json.dumps(config_record(cfg), indent=4))


def save_checkpoint(
    output_dir: Path,
    env_steps: int,
    total_env_steps: int,
    *,
    policy,
    preprocessor,
    postprocessor,
    cfg,
    optimizers: dict[str, torch.optim.Optimizer],
    frozen: torch.nn.Module,
    critic: torch.nn.Module | None,
    rank_states: list[dict],
) -> Path:
    """Write checkpoints/<env_steps> atomically and point checkpoints/last at it. Main process only."""
    assert_finite(policy, "policy")
    if critic is not None:
        assert_finite(critic, "critic")
    final = get_step_checkpoint_dir(Path(output_dir), max(total_env_steps, env_steps), env_steps)
    if final.is_dir():  # this step is saved (complete: only whole checkpoints are renamed into place)
        point_last_at(final)
        return final
    final.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_staging_in(final.parent)  # killed saves of any step (never a whole checkpoint or `last`)
    tmp = staging_dir(final)
    try:
        pretrained = pretrained_dir(tmp)
        policy.save_pretrained(pretrained)
        preprocessor.save_pretrained(pretrained)
        postprocessor.save_pretrained(pretrained)
        save_config(cfg, pretrained / FINETUNE_CONFIG)
        save_training_state(tmp, env_steps, optimizers, None, num_processes=len(rank_states))
        state_dir = training_state_dir(tmp)
        save_file({k: v.contiguous() for k, v in frozen.state_dict().items()}, state_dir / FROZEN_MODEL)
        if critic is not None:
            save_file({k: v.contiguous() for k, v in critic.state_dict().items()}, state_dir / CRITIC)
        for rank, state in enumerate(rank_states):
            torch.save(state, state_dir / rank_state_file(rank))
        tmp.rename(final)  # not move_into_place: a saved step is never replaced
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    point_last_at(final)
    return final


def load_training_state(
    checkpoint_dir: Path,
    rank: int,
    optimizers: dict[str, torch.optim.Optimizer],
    frozen: torch.nn.Module,
    critic,
) -> dict:
    """Restore optimizers, frozen copy and critic in place; return this process's saved state."""
    state_dir = training_state_dir(checkpoint_dir)
    path = state_dir / rank_state_file(rank)
    if not path.exists():
        raise FileNotFoundError(
            f"{path} is missing: the run being resumed used fewer processes than this one (rank {rank})."
        )
    for name in optimizers:
        if not (state_dir / name).is_dir():
            raise FileNotFoundError(
                f"{state_dir / name} is missing: the run being resumed had no '{name}' optimizer "
                "(another --finetune.advantage or an older version)."
            )
    load_optimizer_state(optimizers, state_dir)
    frozen.load_state_dict(load_file(state_dir / FROZEN_MODEL))
    if critic is not None:
        critic.load_state_dict(load_file(state_dir / CRITIC))
    return torch.load(path, weights_only=False)


def rank_state(counters: RunCounters, target, return_scaler) -> dict:
    """This process's part of a checkpoint: counters, RNG, target buffer, reward scale."""
    return {
        "counters": counters.state_dict(),
        "rng": get_rng_state(),
        "target_buffer": target.state_dict() if target is not None else None,
        "return_scaler": return_scaler.state_dict() if return_scaler is not None else None,
    }


def restore_state(
    checkpoint_dir: Path,
    rank: int,
    optimizers: dict[str, torch.optim.Optimizer],
    frozen: torch.nn.Module,
    critic: torch.nn.Module | None,
    target,
    return_scaler,
) -> RunCounters:
    """Everything a checkpoint holds besides the policy (loaded with the run): optimizers, frozen copy,
    critic, target buffer and reward scale in place, this process's RNG; returns its counters."""
    state = load_training_state(checkpoint_dir, rank, optimizers, frozen, critic)
    counters = RunCounters.from_state_dict(state["counters"])
    if target is not None and state["target_buffer"] is not None:
        target.load_state_dict(state["target_buffer"])
    if return_scaler is not None and state.get("return_scaler") is not None:
        return_scaler.load_state_dict(state["return_scaler"])
    set_rng_state(state["rng"])
    logger.info(
        f"Resumed from {checkpoint_dir} at iteration {counters.iteration}, {counters.env_steps} env steps"
    )
    return counters
