"""LeRobot's PushT (`--env.type=pusht`, gym-pusht) in our loops: the wrapped env plays LeRobot's episodes,
runs on past a success only when asked, is refused in pixel mode; the scripted pusher makes mixed-quality data
that the collector writes as a LeRobotDataset."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import run_cli
from lerobot.envs.configs import PushtEnv
from lerobot.envs.factory import make_env

from lerobot_sodp.constants import ACTION, NEXT_SUCCESS, OBS_ENV_STATE, OBS_STATE
from lerobot_sodp.data.collection.collectors import NoisyExpert, collect_episodes, pusht_scripted_behavior
from lerobot_sodp.envs.base import task_suite
from lerobot_sodp.envs.pusht import STATE_OBS_TYPE

EPISODE = 20


def suite(episode_length: int = EPISODE):
    return task_suite(PushtEnv(obs_type=STATE_OBS_TYPE, episode_length=episode_length))


def test_the_wrapped_env_plays_lerobots_pusht_episodes():
    cfg = PushtEnv(obs_type=STATE_OBS_TYPE, episode_length=EPISODE)
    ours = task_suite(cfg).make_single_env()
    theirs = make_env(cfg, n_envs=1)["pusht"][0]  # lerobot-eval's env, vectorised as lerobot-eval does
    rng = np.random.default_rng(0)
    obs, info = ours.reset(seed=5)
    their_obs, _ = theirs.reset(seed=[5])
    assert set(obs) == {"environment_state", "agent_pos"}
    assert obs["environment_state"].shape == (16,) and obs["agent_pos"].shape == (2,)
    assert all(v.dtype == np.float32 for v in obs.values())
    assert np.array_equal(ours.state_vector(), np.r_[info["pos_agent"], info["block_pose"]])
    for step in range(EPISODE):
        action = rng.uniform(100, 400, size=2)
        obs, reward, terminated, truncated, info = ours.step(action)
        their_obs, their_reward, _, their_truncated, _ = theirs.step(action[None])
        last = step == EPISODE - 1  # LeRobot's vector env then returns the next episode's first observation
        for key in obs if not last else ():
            assert np.array_equal(obs[key], their_obs[key][0].astype(np.float32)), (step, key)
        assert reward == their_reward[0]
        assert truncated == bool(their_truncated[0]) == last
    theirs.close()


@pytest.mark.parametrize("terminate", [True, False])
def test_a_success_ends_the_episode_unless_full_episodes_are_asked_for(terminate):
    env = suite(episode_length=6).make_single_env(terminate_on_success=terminate)
    env.reset(seed=0)
    pusht = env.unwrapped  # put the T on its goal pose: the first step is a success
    pusht.agent.position, pusht.block.angle, pusht.block.position = (50, 50), np.pi / 4, (256, 256)
    steps = []
    done = False
    while not done:
        _, reward, terminated, truncated, info = env.step(np.array([50.0, 50.0]))
        steps.append((terminated, truncated, info["is_success"], reward))
        done = terminated or truncated
    if terminate:
        assert steps == [(True, False, True, 1.0)]
    else:
        assert steps == [(False, False, True, 1.0)] * 5 + [(False, True, True, 1.0)]


def test_the_default_keeps_gym_pushts_rule_of_ending_at_success():
    env = suite(episode_length=6).make_single_env()
    env.reset(seed=0)
    pusht = env.unwrapped
    pusht.agent.position, pusht.block.angle, pusht.block.position = (50, 50), np.pi / 4, (256, 256)
    assert env.step(np.array([50.0, 50.0]))[2] is True


def test_pixels_and_other_tasks_are_refused_with_the_flag_to_give():
    with pytest.raises(ValueError, match="--env.obs_type=pixels_agent_pos.*--env.obs_type=environment_state"):
        task_suite(PushtEnv())
    with pytest.raises(ValueError, match="one task, PushT-v0; got 'PushT-v9'"):
        suite().make_single_env("PushT-v9")


def test_the_scripted_pusher_succeeds_sometimes_and_covers_most_of_the_goal():
    pusher = lambda task, seed: pusht_scripted_behavior(0.0, 0.0, seed)  # noqa: E731
    episodes = list(collect_episodes(suite(300).make_single_env, ["PushT-v0"], pusher, 12, 0, progress=False))
    successes = [bool(e.frames[NEXT_SUCCESS].any()) for e in episodes]
    assert 0 < sum(successes) < len(episodes), successes  # mixed quality, not an expert, not random
    # an episode ends at its first success (gym-pusht's rule), the others run the full 300 steps
    for episode, success in zip(episodes, successes, strict=True):
        assert len(episode.frames[ACTION]) < 300 if success else len(episode.frames[ACTION]) == 300
    actions = np.concatenate([e.frames[ACTION] for e in episodes])
    assert actions.min() >= 0.0 and actions.max() <= 512.0


def test_noise_is_a_fraction_of_the_action_ranges_half_width():
    env = suite().make_single_env()
    env.reset(seed=0)
    act = NoisyExpert(lambda state: np.full(2, 256.0), noise=0.05, random_action_prob=0.0, seed=3)
    actions = np.stack([act(env, {}) for _ in range(4000)])
    assert actions.std(axis=0) == pytest.approx([0.05 * 256] * 2, rel=0.05)
    assert actions.mean(axis=0) == pytest.approx([256.0] * 2, abs=1.0)


def test_collect_writes_a_pusht_dataset_and_refuses_sac_there(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path / "pusht"
    args = ["lerobot-sodp-collect", "--env.type=pusht", f"--env.obs_type={STATE_OBS_TYPE}",
            "--env.episode_length=30", "--n_episodes=2", "--noise=0.05", "--repo_id=local/pusht",
            f"--root={root}", "--progress=false"]  # fmt: skip
    res = run_cli([*args[:1], "--behavior=scripted", *args[1:]])
    assert res.returncode == 0, res.stderr[-3000:]
    ds = LeRobotDataset("local/pusht", root=root)
    assert ds.meta.total_episodes == 2 and ds.meta.total_frames == 60 and ds.fps == 10
    assert ds.meta.features[OBS_STATE]["shape"] == (2,)
    assert ds.meta.features[OBS_ENV_STATE]["shape"] == (16,)
    assert ds.meta.features[ACTION]["shape"] == (2,)
    frame = ds[0]
    assert frame[OBS_STATE].shape == (2,) and frame[ACTION].min() >= 0 and frame[ACTION].max() <= 512
    res = run_cli([*args[:1], "--behavior=sac", *args[1:]])
    assert res.returncode != 0
    assert "--behavior=sac trains on --env.type=metaworld_state or adroit, not --env.type=pusht" in res.stderr
