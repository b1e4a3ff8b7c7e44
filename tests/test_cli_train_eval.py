"""The contract with LeRobot's own CLIs: lerobot-train --policy.type=sodp and lerobot-eval on our env."""

from __future__ import annotations

import json

import pytest
from helpers import make_state_dataset, run_cli, sodp_train_args

# One xdist worker for the whole file under `make test`: its tests share one lerobot-train checkpoint.
pytestmark = pytest.mark.xdist_group("cli_train_eval")


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("train")
    root = make_state_dataset(tmp / "ds", n_episodes=3, length=40)
    out = tmp / "O"
    res = run_cli(sodp_train_args("local/x", root, out))
    assert res.returncode == 0, res.stderr[-3000:]
    # a first run without noise: LeRobot's video decoder finds FFmpeg's libraries (`make sysdeps`), so no
    # torchcodec traceback precedes the training log
    assert "Traceback" not in res.stderr and "Could not load libtorchcodec" not in res.stderr
    return out / "checkpoints" / "last" / "pretrained_model"


def test_lerobot_train_writes_a_sodp_checkpoint(trained):
    cfg = json.loads((trained / "config.json").read_text())
    assert cfg["type"] == "sodp"
    assert cfg["input_features"]["observation.state"]["shape"] == [39]
    assert cfg["output_features"]["action"]["shape"] == [4]
    assert (trained / "model.safetensors").stat().st_size > 1_000_000
    pre = json.loads((trained / "policy_preprocessor.json").read_text())
    names = [s.get("registry_name") for s in pre["steps"]]
    assert names == [
        "rename_observations_processor",
        "to_batch_processor",
        "device_processor",
        "normalizer_processor",
    ]


def test_lerobot_eval_runs_on_metaworld_state(trained, tmp_path):
    out = tmp_path / "E"
    res = run_cli(
        [
            "lerobot-eval",
            f"--policy.path={trained}",
            "--env.type=metaworld_state",
            "--env.task=reach-v3",
            "--env.episode_length=40",
            "--eval.n_episodes=2",
            "--eval.batch_size=2",
            "--policy.device=cpu",
            f"--output_dir={out}",
        ]
    )
    assert res.returncode == 0, res.stderr[-3000:]
    info = json.loads((out / "eval_info.json").read_text())
    group = info["per_group"]["reach-v3"]
    assert group["n_episodes"] == 2
    rewards = info["per_task"][0]["metrics"]["sum_rewards"]
    assert len(rewards) == 2 and all(r > 0 for r in rewards)  # reach-v3 rewards are positive every step


@pytest.mark.slow
def test_acceptance_command_with_default_episode_length(trained, tmp_path):
    res = run_cli(
        [
            "lerobot-eval",
            f"--policy.path={trained}",
            "--env.type=metaworld_state",
            "--env.task=reach-v3",
            "--eval.n_episodes=2",
            "--eval.batch_size=2",
            "--policy.device=cpu",
            f"--output_dir={tmp_path / 'E'}",
        ]
    )
    assert res.returncode == 0, res.stderr[-3000:]
    info = json.loads((tmp_path / "E" / "eval_info.json").read_text())
    assert info["per_group"]["reach-v3"]["n_episodes"] == 2
    rewards = info["per_task"][0]["metrics"]["sum_rewards"]
    assert len(rewards) == 2 and all(r > 0 for r in rewards)  # reach-v3 rewards are positive every step


def test_train_refuses_dataset_without_usable_observation(tmp_path):
    root = make_state_dataset(tmp_path / "ds", n_episodes=2, length=20, obs_key="extra.state")
    res = run_cli(sodp_train_args("local/x", root, tmp_path / "O", steps=2))
    assert res.returncode != 0
    assert "SODP needs at least one usable observation" in res.stderr
    assert "observation.state" in res.stderr


def test_train_refuses_wrong_action_shape(tmp_path):
    root = make_state_dataset(tmp_path / "ds", n_episodes=2, length=20, act_shape=(4, 2))
    res = run_cli(sodp_train_args("local/x", root, tmp_path / "O", steps=2))
    assert res.returncode != 0
    assert "'action' must have shape (A,), got (4, 2)" in res.stderr
