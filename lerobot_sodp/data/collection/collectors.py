"""Data collection in our envs: rollouts by a behaviour (SAC training that keeps its replay buffer: `sac`).

Written against the env protocol every env of ours follows (dict observations whose keys lerobot-eval
maps, `info["is_success"]`, `state_vector()`, `_max_episode_steps`), so the same code records Meta-World
(`metaworld_state`) and Adroit (`adroit`) data. Recorded features are named the LeRobot way:
agent_pos -> observation.state, pointcloud -> observation.pointcloud, environment_state ->
observation.environment_state, any other array key k -> observation.k.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import gymnasium as gym
import numpy as np

from lerobot_sodp.constants import (
    ACTION,
    NEXT_DONE,
    NEXT_REWARD,
    NEXT_SUCCESS,
    OBS_ENV_STATE,
    OBS_POINTCLOUD,
    OBS_STATE,
)
from lerobot_sodp.data.writing.writer import MIN_EPISODE_FRAMES, Episode
from lerobot_sodp.progress import progress as progress_bar

logger = logging.getLogger(__name__)

OBS_KEY_MAP = {"agent_pos": OBS_STATE, "pointcloud": OBS_POINTCLOUD, "environment_state": OBS_ENV_STATE}

# An action function maps (env, observation dict) to an action array.
ActFn = Callable[[gym.Env, dict], np.ndarray]


def feature_key(obs_key: str) -> str:
    """LeRobot dataset key of an env observation key, as lerobot-eval maps it."""
    return OBS_KEY_MAP.get(obs_key, f"observation.{obs_key}")


def env_features(env: gym.Env) -> dict[str, dict]:
    """Dataset features of the transitions recorded in `env`: observations, action, reward, done, success."""
    space = env.observation_space
    if not isinstance(space, gym.spaces.Dict):
        raise TypeError(
            f"{type(env).__name__}: expected a Dict observation space, got {type(space).__name__}"
        )
    features = {}
    for key, sub in space.spaces.items():
        if key == "pixels":
            continue  # images are for videos only; the fast writer stores non-image features
        features[feature_key(key)] = {
            "dtype": str(np.dtype(sub.dtype)),
            "shape": tuple(sub.shape),
            "names": None,
        }
    features[ACTION] = {"dtype": "float32", "shape": tuple(env.action_space.shape), "names": None}
    features[NEXT_REWARD] = {"dtype": "float32", "shape": (1,), "names": None}
    features[NEXT_DONE] = {"dtype": "bool", "shape": (1,), "names": None}
    features[NEXT_SUCCESS] = {"dtype": "bool", "shape": (1,), "names": None}
    return features


def rollout(env: gym.Env, act: ActFn, seed: int, task: str) -> Episode:
    """One episode from `reset(seed)` until terminated or truncated, as an Episode of LeRobot features.

    An `act` with a `reset()` method (a policy with action queues) is reset first."""
    if hasattr(act, "reset"):
        act.reset()
    obs, _ = env.reset(seed=seed)
    keys = [k for k in obs if k != "pixels"]
    frames: dict[str, list] = {feature_key(k): [] for k in keys}
    frames.update({ACTION: [], NEXT_REWARD: [], NEXT_DONE: [], NEXT_SUCCESS: []})
    done = False
    while not done:
        action = np.asarray(act(env, obs), dtype=np.float32)
        for k in keys:
            frames[feature_key(k)].append(np.asarray(obs[k]))
        obs, reward, terminated, truncated, info = env.step(action)
        done = bool(terminated or truncated)
        frames[ACTION].append(action)
        frames[NEXT_REWARD].append(np.float32(reward))
        frames[NEXT_DONE].append(done)
        frames[NEXT_SUCCESS].append(bool(info.get("is_success", False)))
    return Episode(frames={k: np.stack(v) for k, v in frames.items()}, task=task)


def random_behavior(seed: int) -> ActFn:
    """Uniform actions over the action space."""
    rng = np.random.default_rng(seed)

    def act(env: gym.Env, obs: dict) -> np.ndarray:
        space = env.action_space
        return rng.uniform(space.low, space.high).astype(np.float32)

    return act


class NoisyExpert:
    """An expert's action for the env's state vector, plus Gaussian noise of std `noise` times the action
    range's half-width (Meta-World's range is [-1, 1], PushT's [0, 512] pixels) and, with probability
    `random_action_prob`, a uniform random action instead; clipped to the action bounds."""

    def __init__(self, expert: Callable[[np.ndarray], np.ndarray], noise: float, random_action_prob: float,
                 seed: int):  # fmt: skip
        self.expert, self.noise, self.random_action_prob = expert, noise, random_action_prob
        self.rng = np.random.default_rng(seed)

    def reset(self) -> None:
        """A new episode: an expert that keeps a plan starts a new one."""
        if hasattr(self.expert, "reset"):
            self.expert.reset()

    def __call__(self, env: gym.Env, obs: dict) -> np.ndarray:
        space = env.action_space
        if self.rng.random() < self.random_action_prob:
            return self.rng.uniform(space.low, space.high).astype(np.float32)
        action = np.asarray(self.expert(env.state_vector()), dtype=np.float64)
        half_range = (np.asarray(space.high, np.float64) - np.asarray(space.low, np.float64)) / 2.0
        action = action + self.rng.normal(0.0, self.noise, size=action.shape) * half_range
        return np.clip(action, space.low, space.high).astype(np.float32)


def scripted_behavior(task: str, noise: float, random_action_prob: float, seed: int) -> ActFn:
    """Meta-World's scripted expert for `task`, with noise (see `NoisyExpert`)."""
    from metaworld.policies import ENV_POLICY_MAP

    if task not in ENV_POLICY_MAP:
        raise ValueError(
            f"No Meta-World scripted policy for task {task!r}; --behavior=scripted needs a Meta-World task"
        )
    return NoisyExpert(ENV_POLICY_MAP[task]().get_action, noise, random_action_prob, seed)


def pusht_scripted_behavior(noise: float, random_action_prob: float, seed: int) -> ActFn:
    """PushT's greedy pusher (`pusht_scripted.ScriptedPusher`), with noise (see `NoisyExpert`)."""
    from lerobot_sodp.data.collection.pusht_scripted import ScriptedPusher

    return NoisyExpert(ScriptedPusher(), noise, random_action_prob, seed)


def episode_seed(seed: int, task_index: int, episode: int, n_episodes: int) -> int:
    """The reset seed of episode `episode` (0 <= episode < n_episodes) of task `task_index`:
    `seed + task_index * n_episodes + episode`.

    No two episodes of a collection share one: dividing the offset `task_index * n_episodes + episode` by
    `n_episodes` gives quotient `task_index` and remainder `episode`, and Euclid's division is unique, so
    the offsets of T tasks' episodes are 0 .. T * n_episodes - 1, each once. Task 0 keeps `seed + episode`."""
    if not 0 <= episode < n_episodes:
        raise ValueError(f"episode {episode} is outside 0 .. {n_episodes - 1}")
    return seed + task_index * n_episodes + episode


def collect_episodes(
    make_env: Callable[[str], gym.Env],
    tasks: list[str],
    behavior: Callable[[str, int], ActFn],
    n_episodes: int,
    seed: int,
    progress: bool = True,
):
    """Yield `n_episodes` episodes per task; episode j of task i resets with `episode_seed(seed, i, j,
    n_episodes)`, and task i's behaviour is seeded with its first episode's seed."""
    bar = progress_bar(total=n_episodes * len(tasks), desc="collecting", unit="ep", disable=not progress)
    successes = 0
    for i, task in enumerate(tasks):
        env = make_env(task)
        try:
            act = behavior(task, episode_seed(seed, i, 0, n_episodes))
            for j in range(n_episodes):
                reset_seed = episode_seed(seed, i, j, n_episodes)
                episode = rollout(env, act, seed=reset_seed, task=task)
                successes += bool(episode.frames[NEXT_SUCCESS].any())
                bar.set_postfix(task=task, success=f"{successes}/{bar.n + 1}")
                bar.update(1)
                if len(episode.frames[ACTION]) < MIN_EPISODE_FRAMES:
                    # e.g. a success on the very first step; a dataset cannot hold such an episode
                    logger.warning(
                        "task %s seed %d: skipped a %d-frame episode",
                        task,
                        reset_seed,
                        len(episode.frames[ACTION]),
                    )
                    continue
                yield episode
        finally:
            env.close()
    bar.close()
