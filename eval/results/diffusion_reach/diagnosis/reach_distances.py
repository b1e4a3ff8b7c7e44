"""Deterministic 300-step episodes of a reach DiffusionPolicy checkpoint (5 DDIM steps, episodes not ended at
success): the hand-goal distance over time and the executed actions' size, to tell overshoot (near, then
away) from a slow drift. A diagnosis script (DIAGNOSIS.md), not package code.

    MUJOCO_GL=egl python eval/results/diffusion_reach/diagnosis/reach_distances.py CHECKPOINT N_EPISODES
"""

import sys

import numpy as np
import torch
from lerobot.envs.utils import preprocess_observation
from reach_rollout import load

path, n = sys.argv[1], int(sys.argv[2])
policy, pre, post, env = load(path)
rows = []
for ep in range(n):
    obs, _ = env.reset(seed=100000 + ep)
    policy.reset()
    e = env
    while not hasattr(e, "_env") and hasattr(e, "env"):
        e = e.env
    goal = np.asarray(e._env._target_pos)  # the Meta-World env inside MetaworldStateEnv
    d, a_norm = [], []
    for _ in range(300):
        batch = preprocess_observation({k: v[None] for k, v in obs.items()} if isinstance(obs, dict) else obs)
        batch = pre(batch)
        with torch.no_grad():
            act = post(policy.select_action(batch))
        a = act[0].numpy()
        obs, _, _, _, _ = env.step(a)
        d.append(float(np.linalg.norm(obs["agent_pos"][:3] - goal)))
        a_norm.append(float(np.abs(a[:3]).max()))
    d = np.array(d)
    rows.append((d[0], d.min(), int(d.argmin()), d[-1], np.mean(a_norm[:40]), np.mean(a_norm[-100:])))
    print(
        f"ep {ep}: dist start {d[0]:.3f} min {d.min():.3f} at {d.argmin()} end {d[-1]:.3f} "
        f"|a| first40 {np.mean(a_norm[:40]):.2f} last100 {np.mean(a_norm[-100:]):.2f}",
        flush=True,
    )
means = np.array(rows).mean(0)
fmt = "mean: dist start {:.3f} min {:.3f} at step {:.0f} end {:.3f} |a| first40 {:.2f} last100 {:.2f}"
print(fmt.format(*means))
