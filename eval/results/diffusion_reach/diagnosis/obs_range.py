"""Where a reach DiffusionPolicy's normalised observations leave the data's [-1, 1]: per dim, the largest
|value| over deterministic 300-step episodes, and the step at which the first dim passes 2. A diagnosis
script (DIAGNOSIS.md), not package code.

    MUJOCO_GL=egl python eval/results/diffusion_reach/diagnosis/obs_range.py CHECKPOINT N_EPISODES
"""

import sys

import numpy as np
import torch
from lerobot.envs.utils import preprocess_observation
from reach_rollout import load

path, n = sys.argv[1], int(sys.argv[2])
policy, pre, post, env = load(path)
keys = ("observation.state", "observation.environment_state")
peak = {k: None for k in keys}
first = []
succ = 0
for ep in range(n):
    obs, _ = env.reset(seed=100000 + ep)
    policy.reset()
    first_out, s = None, False
    for step in range(300):
        batch = pre(preprocess_observation({k: v[None] for k, v in obs.items()}))
        for k in keys:
            v = batch[k][0].abs().numpy()
            peak[k] = v if peak[k] is None else np.maximum(peak[k], v)
            if first_out is None and v.max() > 2:
                first_out = (step, k, int(v.argmax()), float(v.max()))
        with torch.no_grad():
            a = post(policy.select_action(batch))[0].numpy()
        obs, _, _, _, info = env.step(a)
        s = s or bool(info.get("is_success", False))
    succ += s
    first.append(first_out)
    print(f"ep {ep}: success {s} first |norm|>2: {first_out}", flush=True)
print("success", succ, "/", n)
for k in keys:
    print(k, "peak |norm| per dim:", np.round(peak[k], 2).tolist())
