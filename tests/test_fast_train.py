"""`lerobot-sodp-train` is lerobot-train with a faster data path: same seed, same weights, same resume."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from helpers import make_state_dataset, run_cli, run_module, sodp_train_args
from safetensors.torch import load_file

from lerobot_sodp.data.loading.columns import CACHE_ENV

# One xdist worker for the whole file under `make test`: its tests share one pair of lerobot-train runs.
pytestmark = pytest.mark.xdist_group("fast_train")

FAST = "lerobot_sodp.scripts.train"


def _train(fast: bool, args: list[str], env: dict) -> str:
    res = run_module(FAST, args[1:], env=env) if fast else run_cli(args, env=env)
    assert res.returncode == 0, res.stderr[-3000:]
    return res.stdout + res.stderr


def _weights(out: Path, step: int) -> dict[str, torch.Tensor]:
    return load_file(out / "checkpoints" / f"{step:06d}" / "pretrained_model" / "model.safetensors")


def _assert_same_weights(a: dict, b: dict) -> None:
    assert a.keys() == b.keys() and len(a) > 10
    for key in a:
        assert torch.equal(a[key], b[key]), key


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """20 steps through lerobot-train and through the fast path (checkpoints at 10 and 20), same seed."""
    tmp = tmp_path_factory.mktemp("fast_train")
    root = make_state_dataset(tmp / "ds", n_episodes=3, length=30, tasks=("a", "b"))
    env = {CACHE_ENV: str(tmp / "cache")}
    outs, logs = {}, {}
    for fast in (False, True):
        outs[fast] = tmp / ("fast" if fast else "lerobot")
        extra = ("--seed=7", "--save_freq=10", "--log_freq=10")
        logs[fast] = _train(fast, sodp_train_args("local/x", root, outs[fast], steps=20, extra=extra), env)
    return tmp, outs, logs, env


def test_the_same_seed_trains_identical_weights(runs):
    _, outs, logs, _ = runs
    assert "MiB of columns (memory)" in logs[True] and "MiB of columns" not in logs[False]
    for step in (10, 20):
        _assert_same_weights(_weights(outs[False], step), _weights(outs[True], step))
    configs = [json.loads((o / "checkpoints" / "last" / "pretrained_model" / "train_config.json").read_text())
               for o in (outs[False], outs[True])]  # fmt: skip
    for cfg in configs:
        cfg.pop("output_dir")
    assert configs[0] == configs[1]


def test_resume_through_the_fast_path_matches_lerobot_train(runs):
    """Both resume from their step-10 checkpoint with a spawned loader worker. LeRobot's resume is not
    bit-equal to an uninterrupted run (the loader draws its seed again), so the reference is its resume."""
    tmp, outs, _, env = runs
    resumed = {}
    for fast in (False, True):
        ckpt = outs[fast] / "checkpoints" / "000010" / "pretrained_model" / "train_config.json"
        resumed[fast] = tmp / f"resumed_{fast}"
        args = ["lerobot-train", f"--config_path={ckpt}", "--resume=true", "--steps=20", "--num_workers=1",
                f"--output_dir={resumed[fast]}"]  # fmt: skip
        log = _train(fast, args, env)
        assert "Resuming data order at epoch" in log and ("MiB of columns" in log) == fast
        state = resumed[fast] / "checkpoints" / "000020" / "training_state"
        assert json.loads((state / "training_step.json").read_text())["step"] == 20
    _assert_same_weights(_weights(resumed[False], 20), _weights(resumed[True], 20))
