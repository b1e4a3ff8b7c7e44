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

A checkpoint is written to a hidden staging sibling (`.<step>.tmp-<pid>-<id>`, as every writer here:
`lerobot_sodp.data.writing.staging`) and renamed into place, and refused if any weight is not finite, so a
NaN never reaches a checkpoint; `last` is swapped with one atomic rename (LeRobot's `update_last_checkpoint`
unlinks it first), so a kill at any moment leaves `last` on a complete checkpoint. A step already saved is
never replaced or deleted; the next save removes what killed saves left.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import draccus
import torch
from lerobot.common.train_utils import get_step_checkpoint_dir, save_training_state
from lerobot.optim import load_optimizer_state
from lerobot.utils.constants import (
    CHECKPOINTS_DIR,
    LAST_CHECKPOINT_LINK,
    PRETRAINED_MODEL_DIR,
    TRAINING_STATE_DIR,
)
from safetensors.torch import load_file, save_file

from lerobot_sodp.data.writing.staging import remove_stale_staging_in, staging_dir

FINETUNE_CONFIG = "finetune_config.json"
FROZEN_MODEL = "frozen_model.safetensors"
CRITIC = "critic.safetensors"


def rank_state_file(rank: int) -> str:
    return f"finetune_state_rank{rank}.pt"


def last_checkpoint_dir(output_dir: Path) -> Path:
    return Path(output_dir) / CHECKPOINTS_DIR / LAST_CHECKPOINT_LINK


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


def save_config(cfg, path: Path) -> None:
    try:
        with open(path, "w") as f, draccus.config_type("json"):
            draccus.dump(cfg, f, indent=4)
    except Exception:  # noqa: BLE001 - a config that draccus cannot dump still gets a readable record
        from dataclasses import asdict

        path.write_text(json.dumps(asdict(cfg), indent=4, default=str))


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
        pretrained = tmp / PRETRAINED_MODEL_DIR
        policy.save_pretrained(pretrained)
        preprocessor.save_pretrained(pretrained)
        postprocessor.save_pretrained(pretrained)
        save_config(cfg, pretrained / FINETUNE_CONFIG)
        save_training_state(tmp, env_steps, optimizers, None, num_processes=len(rank_states))
        state_dir = tmp / TRAINING_STATE_DIR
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
    state_dir = Path(checkpoint_dir) / TRAINING_STATE_DIR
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


def pretrained_dir(checkpoint_dir: Path) -> Path:
    return Path(checkpoint_dir) / PRETRAINED_MODEL_DIR
