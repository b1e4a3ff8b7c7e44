"""A 1-frame episode (success on the first step) cannot be stored: the collector skips it."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from lerobot_sodp.data.collection.collectors import collect_episodes, env_features, random_behavior
from lerobot_sodp.data.writing.writer import Episode, write_dataset


class EndsAfter(gym.Env):
    """Episode j lasts 1 + (j % 3) steps."""

    observation_space = gym.spaces.Dict({"agent_pos": gym.spaces.Box(-1, 1, (3,), np.float32)})
    action_space = gym.spaces.Box(-1, 1, (2,), np.float32)

    def reset(self, seed=None, options=None):
        self.left = 1 + (seed % 3)
        return {"agent_pos": np.zeros(3, np.float32)}, {}

    def step(self, action):
        self.left -= 1
        return (
            {"agent_pos": np.ones(3, np.float32)},
            1.0,
            self.left == 0,
            False,
            {"is_success": self.left == 0},
        )


def test_collector_skips_one_frame_episodes_and_writer_refuses_them(tmp_path):
    episodes = list(
        collect_episodes(
            lambda task: EndsAfter(), ["toy"], lambda t, s: random_behavior(s), 6, 0, progress=False
        )
    )
    assert [len(e.frames["action"]) for e in episodes] == [2, 3, 2, 3]  # seeds 0 and 3 gave 1-frame episodes
    one = Episode(frames={k: v[:1] for k, v in episodes[0].frames.items()}, task="toy")
    with pytest.raises(ValueError, match="has 1 frame"):
        write_dataset(
            [one], repo_id="local/x", root=tmp_path / "ds", fps=10, features=env_features(EndsAfter())
        )
    assert not (tmp_path / "ds").exists()
