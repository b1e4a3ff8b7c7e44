"""Data collection in our envs: rollouts by a behaviour, and SAC training that keeps its replay buffer.

Written against the env protocol every env of ours follows (dict observations whose keys lerobot-eval
maps, `info["is_success"]`, `state_vector()`, `_max_episode_steps`), so the same code records Meta-World
(`metaworld_state`) and Adroit (`adroit`) data. Recorded features are named the LeRobot way:
agent_pos -> observation.state, pointcloud -> observation.pointcloud, environment_state ->
observation.environment_state, any other array key k -> observation.k.
"""

from __future__ import annotations

import logging
import shutil
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np

from lerobot_sodp.cli_errors import ExistingOutputError
from lerobot_sodp.constants import (
    ACTION,
    NEXT_DONE,
    NEXT_REWARD,
    NEXT_SUCCESS,
    OBS_ENV_STATE,
    OBS_POINTCLOUD,
    OBS_STATE,
)
from lerobot_sodp.data.writing.staging import remove_stale_staging, staging_dir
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


def scripted_behavior(task: str, noise: float, random_action_prob: float, seed: int) -> ActFn:
    """Meta-World's scripted expert for `task`, plus Gaussian noise (std `noise`) and, with probability
    `random_action_prob`, a uniform random action instead; clipped to the action bounds."""
    from metaworld.policies import ENV_POLICY_MAP

    if task not in ENV_POLICY_MAP:
        raise ValueError(
            f"No Meta-World scripted policy for task {task!r}; --behavior=scripted needs a Meta-World task"
        )
    policy = ENV_POLICY_MAP[task]()
    rng = np.random.default_rng(seed)

    def act(env: gym.Env, obs: dict) -> np.ndarray:
        space = env.action_space
        if rng.random() < random_action_prob:
            return rng.uniform(space.low, space.high).astype(np.float32)
        action = np.asarray(policy.get_action(env.state_vector()), dtype=np.float64)
        action = action + rng.normal(0.0, noise, size=action.shape)
        return np.clip(action, space.low, space.high).astype(np.float32)

    return act


def collect_episodes(
    make_env: Callable[[str], gym.Env],
    tasks: list[str],
    behavior: Callable[[str, int], ActFn],
    n_episodes: int,
    seed: int,
    progress: bool = True,
):
    """Yield `n_episodes` episodes per task; episode j of task i resets with seed `seed + 1000 * i + j`."""
    bar = progress_bar(total=n_episodes * len(tasks), desc="collecting", unit="ep", disable=not progress)
    successes = 0
    for i, task in enumerate(tasks):
        env = make_env(task)
        try:
            act = behavior(task, seed + 1000 * i)
            for j in range(n_episodes):
                episode = rollout(env, act, seed=seed + 1000 * i + j, task=task)
                successes += bool(episode.frames[NEXT_SUCCESS].any())
                bar.set_postfix(task=task, success=f"{successes}/{bar.n + 1}")
                bar.update(1)
                if len(episode.frames[ACTION]) < MIN_EPISODE_FRAMES:
                    # e.g. a success on the very first step; a dataset cannot hold such an episode
                    logger.warning(
                        "task %s seed %d: skipped a %d-frame episode",
                        task,
                        seed + 1000 * i + j,
                        len(episode.frames[ACTION]),
                    )
                    continue
                yield episode
        finally:
            env.close()
    bar.close()


class FlatStateEnv(gym.Env):
    """Flat-Box view of one of our envs for stable-baselines3 (obs = `state_vector()`), recording every
    transition in insertion order: the flat replay-buffer layout, with success flags SB3 does not keep."""

    def __init__(self, env: gym.Env):
        self.env = env
        dim = int(np.asarray(env.state_vector()).shape[0]) if hasattr(env, "state_vector") else None
        if dim is None:
            raise TypeError(f"{type(env).__name__} has no state_vector(); SAC needs a flat state")
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(dim,), dtype=np.float32)
        self.action_space = env.action_space
        self.record: dict[str, list] = {
            "observations": [],
            "actions": [],
            "rewards": [],
            "dones": [],
            "success": [],
        }
        self._obs = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        _, info = self.env.reset(seed=seed, options=options)
        self._obs = np.asarray(self.env.state_vector(), dtype=np.float32)
        return self._obs.copy(), info

    def step(self, action):
        _, reward, terminated, truncated, info = self.env.step(action)
        rec = self.record
        rec["observations"].append(self._obs)
        rec["actions"].append(np.asarray(action, dtype=np.float32))
        rec["rewards"].append(np.float32(reward))
        rec["dones"].append(bool(terminated or truncated))
        rec["success"].append(bool(info.get("is_success", False)))
        self._obs = np.asarray(self.env.state_vector(), dtype=np.float32)
        return self._obs.copy(), reward, terminated, truncated, info

    def buffer(self) -> dict[str, np.ndarray]:
        """The recorded transitions as flat-layout arrays."""
        rec = self.record
        return {
            "observations": np.stack(rec["observations"]).astype(np.float32),
            "actions": np.stack(rec["actions"]).astype(np.float32),
            "rewards": np.asarray(rec["rewards"], dtype=np.float32),
            "dones": np.asarray(rec["dones"], dtype=np.float32),
            "success": np.asarray(rec["success"], dtype=np.float32),
        }

    def close(self):
        self.env.close()


def train_sac(
    env: gym.Env,
    task: str,
    out_dir: Path,
    *,
    steps: int,
    seed: int,
    learning_starts: int = 1000,
    batch_size: int = 256,
    learning_rate: float = 3e-4,
    net_arch: tuple[int, ...] = (256, 256),
    gamma: float = 0.99,
    save_sb3_buffer: bool = False,
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Train SB3 SAC on `env` for `steps` steps; write `<task>.npz` (flat layout: every transition SAC saw,
    in order), `<task>_sac.zip` (the model) and optionally `<task>_replay_buffer.pkl` into `out_dir`."""
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.logger import Logger

    out_dir = Path(out_dir)
    targets = [out_dir / f"{task}.npz", out_dir / f"{task}_sac.zip"]
    if save_sb3_buffer:
        targets.append(out_dir / f"{task}_replay_buffer.pkl")
    existing = [p for p in targets if p.exists()]
    if existing and not overwrite:
        raise ExistingOutputError(f"{existing[0]} already exists; pass --overwrite=true to replace it")
    torch.set_num_threads(1)
    flat = FlatStateEnv(env)
    model = SAC(
        "MlpPolicy",
        flat,
        learning_starts=min(learning_starts, steps),
        batch_size=batch_size,
        learning_rate=learning_rate,
        gamma=gamma,
        buffer_size=max(steps, 1),
        policy_kwargs={"net_arch": list(net_arch)},
        seed=seed,
        device="cpu",
        verbose=0,
    )

    class _Bar(BaseCallback):
        def _on_training_start(self) -> None:
            self.bar = progress_bar(total=steps, desc=f"SAC {task}", unit="step", disable=not progress)

        def _on_step(self) -> bool:
            self.bar.update(1)
            if self.n_calls % 500 == 0:
                recent = flat.record["success"][-500:]
                self.bar.set_postfix(success_rate=f"{np.mean(recent):.2f}")
            return True

        def _on_training_end(self) -> None:
            self.bar.close()

    # No log outputs: SB3's default logger would create an empty SB3-<date> folder in /tmp on every run.
    model.set_logger(Logger(folder=None, output_formats=[]))
    model.learn(total_timesteps=steps, callback=_Bar())
    out_dir.mkdir(parents=True, exist_ok=True)
    remove_stale_staging(out_dir / task)
    tmp = staging_dir(out_dir / task)
    tmp.mkdir()
    try:
        np.savez(tmp / f"{task}.npz", **flat.buffer())
        model.save(tmp / f"{task}_sac.zip")
        if save_sb3_buffer:
            model.save_replay_buffer(tmp / f"{task}_replay_buffer.pkl")
        for target in targets:
            (tmp / target.name).replace(target)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    flat.close()
    return targets[0]
