"""`--env.type=adroit`: config, observation contract, seeds, success and vectorisation."""

from dataclasses import dataclass

import draccus
import numpy as np
import pytest
from lerobot.configs import FeatureType
from lerobot.envs.configs import EnvConfig

from lerobot_sodp.constants import ACTION, OBS_POINTCLOUD, OBS_STATE
from lerobot_sodp.envs.adroit_config import ADROIT_CROP_BOXES, AdroitEnvConfig


@dataclass
class _Cli:
    env: EnvConfig


TASK_DIMS = {"door": (28, 39), "hammer": (26, 46), "pen": (24, 45)}  # action, full flat observation


def test_config_is_registered_and_declares_features():
    args = ["--env.type=adroit", "--env.task=hammer", "--env.n_points=256", "--env.point_dim=6"]
    args += ["--env.crop_low=[-0.4,-0.5,0.01]"]
    cfg = draccus.parse(_Cli, args=args).env
    assert isinstance(cfg, AdroitEnvConfig) and cfg.type == "adroit"
    assert cfg.features[ACTION].shape == (26,) and cfg.features[ACTION].type is FeatureType.ACTION
    assert cfg.features["agent_pos"].shape == (24,)
    assert (
        cfg.features["pointcloud"].shape == (256, 6) and cfg.features["pointcloud"].type is FeatureType.STATE
    )
    assert cfg.features_map == {ACTION: ACTION, "agent_pos": OBS_STATE, "pointcloud": OBS_POINTCLOUD}
    assert AdroitEnvConfig(task="door", proprio="actuated").features["agent_pos"].shape == (28,)
    assert AdroitEnvConfig(task="Pen").task_names() == ["pen"]
    assert cfg.crop_box("hammer") == ((-0.4, -0.5, 0.01), ADROIT_CROP_BOXES["hammer"][1])
    assert AdroitEnvConfig(task="door").crop_box("door") == ADROIT_CROP_BOXES["door"]
    custom = AdroitEnvConfig(task="pen", crop_low=[-0.1, -0.1, 0.0], crop_high=[0.1, 0.1, 0.5])
    assert custom.crop_box("pen") == ((-0.1, -0.1, 0.0), (0.1, 0.1, 0.5))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"task": "relocate"}, "Unknown Adroit task 'relocate'"),
        ({"episode_length": 500}, r"episode_length must be in \[1, 200\]"),
        ({"point_dim": 4}, "point_dim must be 3"),
        ({"proprio": "joints"}, "proprio must be one of"),
        ({"crop_low": [0.0, 0.0]}, "crop_low must be 3 numbers"),
        ({"task": "door,pen"}, "Unknown Adroit task 'door,pen'"),
    ],
)
def test_config_rejects_bad_values(kwargs, message):
    with pytest.raises(ValueError, match=message):
        AdroitEnvConfig(**kwargs)


@pytest.mark.parametrize("task", ["door", "hammer", "pen"])
def test_observation_contract(task):
    act_dim, full_dim = TASK_DIMS[task]
    cfg = AdroitEnvConfig(task=task, n_points=128)
    env = cfg.make_single_env()
    try:
        assert env._max_episode_steps == 200 and env.metadata["render_fps"] == cfg.fps == 100
        assert env.action_space.shape == (act_dim,)
        obs, info = env.reset(seed=0)
        assert info["is_success"] is False
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert set(obs) == {"pointcloud", "agent_pos"}
        assert obs["pointcloud"].shape == (128, 3) and obs["pointcloud"].dtype == np.float32
        assert obs["agent_pos"].shape == (24,) and obs["agent_pos"].dtype == np.float32
        assert env.observation_space.contains(obs)
        # agent_pos = the 24 wrist + finger joints WRJ1..THJ0 of qpos
        model = env.sim.model
        first = model.jnt_qposadr[model.joint("WRJ1").id]
        assert model.jnt_qposadr[model.joint("THJ0").id] == first + 23
        np.testing.assert_allclose(obs["agent_pos"], env.sim.data.qpos[first : first + 24].astype(np.float32))
        assert env.state_vector().shape == (full_dim,) and env.state_vector().dtype == np.float32
        low, high = cfg.crop_box(task)
        assert np.all(obs["pointcloud"] >= np.array(low, dtype=np.float32))
        assert np.all(obs["pointcloud"] <= np.array(high, dtype=np.float32))
        assert len(np.unique(obs["pointcloud"], axis=0)) == 128  # enough points survive the crop
        assert isinstance(reward, float) and not truncated and isinstance(info["is_success"], bool)
        frame = env.render()
        assert frame.shape == (224, 224, 3) and frame.dtype == np.uint8 and frame.std() > 0
    finally:
        env.close()


def _rollout(env, seed, n_steps=3):
    obs, _ = env.reset(seed=seed)
    actions = np.random.default_rng(seed).uniform(-1, 1, size=(n_steps, env.action_space.shape[0]))
    clouds, states = [obs["pointcloud"]], [obs["agent_pos"]]
    for action in actions:
        obs, *_ = env.step(action.astype(np.float32))
        clouds.append(obs["pointcloud"])
        states.append(obs["agent_pos"])
    return np.stack(clouds), np.stack(states)


def test_seed_reproduces_episode_and_point_clouds():
    cfg = AdroitEnvConfig(task="door", n_points=128)
    env_a, env_b = cfg.make_single_env(), cfg.make_single_env()
    try:
        clouds_a, states_a = _rollout(env_a, seed=3)
        clouds_b, states_b = _rollout(env_b, seed=3)
        np.testing.assert_array_equal(clouds_a, clouds_b)
        np.testing.assert_array_equal(states_a, states_b)
        clouds_c, _ = _rollout(env_b, seed=4)  # another seed moves the door
        assert np.abs(clouds_c[0] - clouds_a[0]).max() > 0.01
    finally:
        env_a.close()
        env_b.close()


def test_success_sets_is_success_and_terminates():
    env = AdroitEnvConfig(task="door", n_points=64).make_single_env()
    try:
        env.reset(seed=0)
        _, _, terminated, _, info = env.step(np.zeros(28, dtype=np.float32))
        assert not info["is_success"] and not terminated
        model, data = env.sim.model, env.sim.data
        data.qpos[model.jnt_qposadr[model.joint("door_hinge").id]] = 1.5  # swing the door open
        _, _, terminated, _, info = env.step(np.zeros(28, dtype=np.float32))
        assert info["is_success"] and terminated
    finally:
        env.close()


def test_episode_length_truncates_and_rgb_points():
    env = AdroitEnvConfig(task="pen", episode_length=2, point_dim=6, n_points=64).make_single_env()
    try:
        obs, _ = env.reset(seed=0)
        assert obs["pointcloud"].shape == (64, 6)
        rgb = obs["pointcloud"][:, 3:]
        assert rgb.min() >= 0.0 and rgb.max() <= 1.0 and rgb.std() > 0.01
        assert not env.step(np.zeros(24, dtype=np.float32))[3]
        assert env.step(np.zeros(24, dtype=np.float32))[3]
    finally:
        env.close()


def test_create_envs_gives_one_vector_env_per_task():
    envs = AdroitEnvConfig(task="pen", n_points=32).create_envs(n_envs=2, use_async_envs=False)
    assert list(envs) == ["pen"] and list(envs["pen"]) == [0]
    vec = envs["pen"][0]
    try:
        obs, _ = vec.reset(seed=[0, 1])
        assert obs["pointcloud"].shape == (2, 32, 3) and obs["agent_pos"].shape == (2, 24)
        obs, *_ = vec.step(np.zeros((2, 24), dtype=np.float32))
        assert obs["pointcloud"].shape == (2, 32, 3)
    finally:
        vec.close()
