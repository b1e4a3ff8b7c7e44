"""Deterministic scoring of a SAC actor (either backend): its mean action on the flat state it learned from.

Shared by the collector's learning curve and by the SAC row's evaluator (`eval/reproduce_lib/sac_eval.py`),
so a curve point and a final score measure the same thing.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np


def evaluate_actor(model, env: gym.Env, n_episodes: int, seed: int) -> dict:
    """Success rate (fraction of episodes with a success at any step), mean return and episode lengths over
    `n_episodes` episodes of `env`, episode i reset with `seed + i`."""
    successes, returns, lengths = [], [], []
    for i in range(n_episodes):
        env.reset(seed=seed + i)
        total, success, steps = 0.0, False, 0
        while True:
            obs = np.asarray(env.state_vector(), dtype=np.float32)
            action, _ = model.predict(obs, deterministic=True)
            _, reward, terminated, truncated, info = env.step(np.asarray(action, dtype=np.float32))
            total += float(reward)
            steps += 1
            success = success or bool(info.get("is_success", False))
            if terminated or truncated:
                break
        successes.append(success)
        returns.append(total)
        lengths.append(steps)
    return {
        "success_rate": float(np.mean(successes)),
        "avg_return": float(np.mean(returns)),
        "episodes": n_episodes,
        "episode_lengths": lengths,
    }
