"""The Meta-World state env's `split_state` option: the observation a LeRobot DiffusionPolicy needs
(observation.state and observation.environment_state), while SODP's default 39-d state stays as it is; and
a dataset our collector writes with it."""

from __future__ import annotations

import json

import numpy as np
from helpers import run_cli
from lerobot.envs.utils import env_to_policy_features

from lerobot_sodp.constants import OBS_ENV_STATE, OBS_STATE
from lerobot_sodp.envs.metaworld_config import MetaworldStateEnvConfig


def test_split_state_observes_hand_and_environment_apart_and_the_default_is_unchanged():
    whole_cfg, split_cfg = (
        MetaworldStateEnvConfig(task="reach-v3"),
        MetaworldStateEnvConfig(task="reach-v3", split_state=True),
    )
    assert {k: tuple(f.shape) for k, f in env_to_policy_features(whole_cfg).items() if k != "action"} == {
        OBS_STATE: (39,)
    }
    assert {k: tuple(f.shape) for k, f in env_to_policy_features(split_cfg).items() if k != "action"} == {
        OBS_STATE: (4,),
        OBS_ENV_STATE: (35,),
    }
    whole, split = whole_cfg.make_single_env(), split_cfg.make_single_env()
    try:
        a, _ = whole.reset(seed=3)
        b, _ = split.reset(seed=3)
        assert set(a) == {"agent_pos"} and a["agent_pos"].shape == (39,)
        assert set(b) == {"agent_pos", "environment_state"}
        np.testing.assert_array_equal(
            np.concatenate([b["agent_pos"], b["environment_state"]]), a["agent_pos"]
        )
        action = np.array([0.5, -0.2, 0.1, 0.0], dtype=np.float32)
        a, *_ = whole.step(action)
        b, *_ = split.step(action)
        np.testing.assert_array_equal(
            np.concatenate([b["agent_pos"], b["environment_state"]]), a["agent_pos"]
        )
        assert split.observation_space["environment_state"].shape == (35,)
    finally:
        whole.close()
        split.close()


def test_the_collector_writes_the_environment_state_of_a_split_env(tmp_path):
    root = tmp_path / "data"
    res = run_cli(
        [
            "lerobot-sodp-collect", "--behavior=scripted", "--env.task=reach-v3", "--env.split_state=true",
            "--env.episode_length=30", "--n_episodes=2", "--repo_id=local/split", f"--root={root}",
        ]
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    features = json.loads((root / "meta" / "info.json").read_text())["features"]
    assert features[OBS_STATE]["shape"] == [4] and features[OBS_ENV_STATE]["shape"] == [35]
