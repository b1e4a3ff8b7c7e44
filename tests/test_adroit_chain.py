"""Adroit point clouds end to end: lerobot-sodp-collect -> lerobot-train -> lerobot-eval -> fine-tune."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers import run_cli, sodp_train_args
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_sodp.constants import OBS_POINTCLOUD, OBS_STATE
from lerobot_sodp.finetune.metrics import read_metrics

ADROIT_POLICY = ["--policy.n_obs_steps=2", "--policy.horizon=4", "--policy.n_action_steps=3"]


def _collect(root, episode_length: int) -> None:
    res = run_cli(
        [
            "lerobot-sodp-collect",
            "--env.type=adroit",
            "--env.task=door",
            "--behavior=random",
            "--n_episodes=2",
            f"--env.episode_length={episode_length}",
            "--repo_id=local/door",
            f"--root={root}",
            "--progress=false",
        ]
    )
    assert res.returncode == 0, res.stderr[-3000:]


def _train(root, out, steps: int) -> None:
    res = run_cli(sodp_train_args("local/door", root, out, steps=steps, extra=tuple(ADROIT_POLICY)))
    assert res.returncode == 0, res.stderr[-3000:]


def _eval(model, out, extra: list[str]) -> dict:
    res = run_cli(
        [
            "lerobot-eval",
            f"--policy.path={model}",
            "--env.type=adroit",
            "--env.task=door",
            "--eval.n_episodes=1",
            "--eval.batch_size=1",
            "--policy.device=cpu",
            f"--output_dir={out}",
            *extra,
        ]
    )
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads((out / "eval_info.json").read_text())


def test_collect_train_eval_on_adroit_point_clouds(tmp_path):
    root = tmp_path / "door"
    _collect(root, episode_length=12)
    ds = LeRobotDataset("local/door", root=root)
    assert ds.meta.total_episodes == 2 and len(ds) == 24 and ds.fps == 100
    frame = ds[0]
    assert frame[OBS_POINTCLOUD].shape == (512, 3) and frame[OBS_STATE].shape == (24,)
    assert frame["action"].shape == (28,)
    stats = ds.meta.stats[OBS_POINTCLOUD]
    assert np.asarray(stats["min"]).shape[-1] == 3  # per-xyz stats of the (N, 3) feature

    _train(root, tmp_path / "O", steps=4)
    model = tmp_path / "O" / "checkpoints" / "last" / "pretrained_model"
    cfg = json.loads((model / "config.json").read_text())
    assert cfg["input_features"][OBS_POINTCLOUD] == {"type": "STATE", "shape": [512, 3]}
    assert cfg["input_features"][OBS_STATE]["shape"] == [24]
    assert cfg["output_features"]["action"]["shape"] == [28]

    info = _eval(model, tmp_path / "E", ["--env.episode_length=12"])
    assert info["per_group"]["door"]["n_episodes"] == 1
    assert len(info["per_task"][0]["metrics"]["sum_rewards"]) == 1

    # SODP fine-tuning on the point-cloud env (async workers, pipelined groups), then lerobot-eval again
    res = run_cli(
        [
            "lerobot-sodp-finetune", f"--policy.path={model}", "--env.type=adroit", "--env.task=door",
            "--env.episode_length=12", "--finetune.n_envs=2", "--finetune.total_env_steps=48",
            "--finetune.n_init_episodes=2", "--finetune.max_init_episodes=2",
            "--finetune.critic_warmup_iterations=0", "--finetune.minibatch_size=8",
            "--finetune.n_eval_episodes=2", "--finetune.final_eval_episodes=2", "--finetune.torch_threads=1",
            "--policy.device=cpu",
            f"--output_dir={tmp_path / 'FT'}",
        ]
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    rows = read_metrics(tmp_path / "FT" / "metrics.csv")
    assert [r["phase"] for r in rows] == ["pretrained", "seed", "train"]
    # 24 env steps of seeding, then one fine-tune iteration: the budget counts both
    assert int(rows[-1]["env_steps"]) == 48 and int(rows[-1]["seed_env_steps"]) == 24
    assert rows[-1]["loss_ppo"] != ""
    tuned = tmp_path / "FT" / "checkpoints" / "last" / "pretrained_model"
    info = _eval(tuned, tmp_path / "E2", ["--env.episode_length=12"])
    assert info["per_group"]["door"]["n_episodes"] == 1


@pytest.mark.slow
def test_acceptance_commands_with_default_episode_length(tmp_path):
    """The issue's commands as written: 200-step episodes, an Adroit policy preset, one eval episode."""
    root = tmp_path / "door"
    _collect(root, episode_length=200)
    _train(root, tmp_path / "O", steps=50)
    info = _eval(tmp_path / "O" / "checkpoints" / "last" / "pretrained_model", tmp_path / "E", [])
    assert info["per_group"]["door"]["n_episodes"] == 1
