"""`metaworld_state`: LeRobot's env contract on real Meta-World v3."""

from __future__ import annotations

import numpy as np
import pytest

from lerobot_sodp.envs.metaworld_config import MT10_TASKS, MetaworldStateEnvConfig, resolve_metaworld_tasks


@pytest.fixture
def env():
    e = MetaworldStateEnvConfig(task="reach-v3").make_single_env()
    yield e
    e.close()


def test_observation_action_and_limits(env):
    obs, info = env.reset(seed=0)
    assert set(obs) == {"agent_pos"}
    assert obs["agent_pos"].shape == (39,) and obs["agent_pos"].dtype == np.float32
    assert info["is_success"] is False
    assert env._max_episode_steps == 500
    assert env.metadata["render_fps"] == 80
    assert env.action_space.shape == (4,)
    np.testing.assert_array_equal(env.state_vector(), obs["agent_pos"])
    frame = env.render()
    assert frame.shape == (224, 224, 3) and frame.dtype == np.uint8 and frame.std() > 0
    assert env.sim.model.vis.quality.shadowsize == 0  # cheap video frames by default


def test_render_shadows_option_keeps_metaworlds_shadow_map():
    e = MetaworldStateEnvConfig(task="reach-v3", render_shadows=True, render_size=32).make_single_env()
    e.reset(seed=0)
    try:
        assert e.sim.model.vis.quality.shadowsize > 0 and e.render().shape == (32, 32, 3)
    finally:
        e.close()


def test_seed_fixes_the_episode(env):
    actions = np.random.default_rng(0).uniform(-1, 1, size=(20, 4)).astype(np.float32)

    def roll(seed):
        obs, _ = env.reset(seed=seed)
        traj = [obs["agent_pos"]]
        for a in actions:
            traj.append(env.step(a)[0]["agent_pos"])
        return np.stack(traj)

    a, b, c = roll(3), roll(3), roll(4)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a[0], c[0])  # another seed draws another goal/object configuration


def test_success_comes_from_metaworld_and_terminates(env):
    """Meta-World's scripted reach policy succeeds; success sets is_success and ends the episode."""
    from metaworld.policies import SawyerReachV3Policy

    expert = SawyerReachV3Policy()
    obs, _ = env.reset(seed=1)
    for _ in range(200):
        obs, reward, terminated, truncated, info = env.step(expert.get_action(obs["agent_pos"]))
        if terminated:
            break
    assert info["is_success"] is True and terminated and not truncated
    assert reward > 0


def test_truncates_at_episode_length():
    e = MetaworldStateEnvConfig(
        task="push-v3", episode_length=5, terminate_on_success=False
    ).make_single_env()
    e.reset(seed=0)
    flags = [e.step(np.zeros(4, dtype=np.float32))[3] for _ in range(5)]
    e.close()
    assert flags == [False, False, False, False, True]


def test_task_groups_and_names():
    assert resolve_metaworld_tasks("mt10") == list(MT10_TASKS)
    assert len(resolve_metaworld_tasks("mt50")) == 50
    assert resolve_metaworld_tasks("reach-v2, push-v3") == ["reach-v3", "push-v3"]
    with pytest.raises(ValueError, match="Unknown Meta-World task 'reach-v9'"):
        resolve_metaworld_tasks("reach-v9")
    with pytest.raises(ValueError, match="episode_length"):
        MetaworldStateEnvConfig(episode_length=501)


def test_create_envs_gives_one_group_per_task():
    cfg = MetaworldStateEnvConfig(task="reach-v3,drawer-close-v3", episode_length=10)
    envs = cfg.create_envs(n_envs=2)
    try:
        assert list(envs) == ["reach-v3", "drawer-close-v3"]
        vec = envs["drawer-close-v3"][0]
        obs, _ = vec.reset(seed=[0, 1])
        assert obs["agent_pos"].shape == (2, 39)
        assert list(vec.call("task")) == ["drawer-close-v3"] * 2
    finally:
        for group in envs.values():
            group[0].close()


def test_async_groups_start_their_workers_only_when_used():
    """`--env.task=mt50` must not start 50 x n_envs worker processes up front."""
    envs = MetaworldStateEnvConfig(task="mt10", episode_length=5).create_envs(n_envs=2, use_async_envs=True)
    try:
        assert len(envs) == 10
        assert all(group[0]._env is None for group in envs.values())  # nothing started yet
        obs, _ = envs["reach-v3"][0].reset(seed=[0, 1])
        assert obs["agent_pos"].shape == (2, 39)
        assert [name for name, g in envs.items() if g[0]._env is not None] == ["reach-v3"]
    finally:
        for group in envs.values():
            group[0].close()


def test_plugin_registers_env_and_policy_for_lerobot():
    from lerobot.configs import PreTrainedConfig
    from lerobot.envs.configs import EnvConfig
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()
    assert "sodp" in PreTrainedConfig.get_known_choices()
    assert "metaworld_state" in EnvConfig.get_known_choices()
    from lerobot.policies.factory import get_policy_class

    assert get_policy_class("sodp").__name__ == "SODPPolicy"


def test_render_frames_off_returns_black_frames_and_keeps_the_episode():
    """`--env.render_frames=false` (evaluation-only runs): black frames, same observations as rendering."""
    on = MetaworldStateEnvConfig(task="reach-v3", render_size=16).make_single_env()
    off = MetaworldStateEnvConfig(task="reach-v3", render_size=16, render_frames=False).make_single_env()
    try:
        obs_on, _ = on.reset(seed=3)
        obs_off, _ = off.reset(seed=3)
        assert on.render().any() and on.render().shape == (16, 16, 3)
        frame = off.render()
        assert frame.shape == (16, 16, 3) and frame.dtype == np.uint8 and not frame.any()
        for key in obs_on:
            np.testing.assert_array_equal(obs_on[key], obs_off[key])
    finally:
        on.close()
        off.close()


def test_video_episodes_films_only_the_first_envs_of_each_task():
    """lerobot-eval films the first 10 episodes of a task; `video_episodes=1` renders real frames for env 0
    of each task group only, the others return black frames of the same size."""
    cfg = MetaworldStateEnvConfig(task="reach-v3,drawer-close-v3", render_size=16, video_episodes=1)
    groups = cfg.create_envs(n_envs=3)
    assert sorted(groups) == ["drawer-close-v3", "reach-v3"]
    for task in groups:
        vec = groups[task][0]
        vec.reset(seed=0)
        frames = [env.render() for env in vec.envs]
        assert frames[0].shape == (16, 16, 3) and frames[0].any()
        assert all(f.shape == (16, 16, 3) and not f.any() for f in frames[1:])
        vec.close()
    every = MetaworldStateEnvConfig(task="reach-v3", render_size=16).create_envs(n_envs=2)["reach-v3"][0]
    every.reset(seed=0)
    assert all(env.render().any() for env in every.envs)
    every.close()
