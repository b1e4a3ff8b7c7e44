"""Collector seeds: no two episodes of a collection reset with the same seed, however many there are."""

from __future__ import annotations

import numpy as np
import pytest

from lerobot_sodp.constants import OBS_STATE
from lerobot_sodp.data.collection.collectors import collect_episodes, episode_seed, random_behavior
from lerobot_sodp.envs.toy_target import ToyTargetEnv

TASKS, EPISODES = 3, 1001  # past 1,000 episodes a task, where `seed + 1000 * i + j` met the next task's


def test_the_old_rule_collides_past_1000_episodes_and_the_new_one_never():
    old = [7 + 1000 * i + j for i in range(TASKS) for j in range(EPISODES)]
    assert len(set(old)) < len(old)  # episode 1000 of task 0 is episode 0 of task 1
    new = [episode_seed(7, i, j, EPISODES) for i in range(TASKS) for j in range(EPISODES)]
    assert sorted(new) == list(range(7, 7 + TASKS * EPISODES))  # each seed once, none skipped
    assert [episode_seed(7, 0, j, EPISODES) for j in range(5)] == [7, 8, 9, 10, 11]  # task 0: seed + j
    with pytest.raises(ValueError, match="outside 0 .. 1000"):
        episode_seed(7, 0, EPISODES, EPISODES)


def test_collected_episodes_of_different_tasks_never_start_alike():
    """The toy env's observations are noise drawn from its reset seed: a shared seed would show as two
    episodes with the same first observation."""

    def make_env(task: str) -> ToyTargetEnv:
        return ToyTargetEnv(obs_dim=3, episode_length=2, terminate_on_success=False)

    tasks = [f"toy{i}" for i in range(TASKS)]
    episodes = list(
        collect_episodes(make_env, tasks, lambda task, seed: random_behavior(seed), EPISODES, 7, False)
    )
    assert len(episodes) == TASKS * EPISODES
    firsts = {episode.frames[OBS_STATE][0].tobytes() for episode in episodes}
    assert len(firsts) == TASKS * EPISODES
    # episode j of task i is the one the seed rule names
    env = make_env("toy1")
    first, _ = env.reset(seed=episode_seed(7, 1, 5, EPISODES))
    np.testing.assert_array_equal(episodes[EPISODES + 5].frames[OBS_STATE][0], first["agent_pos"])
