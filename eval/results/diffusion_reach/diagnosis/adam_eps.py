"""lerobot-sodp-finetune with the planner's Adam epsilon set by ADAM_EPS: a large epsilon turns a fresh
Adam's first steps from sign descent (every weight moved by about lr) into gradient-proportional ones. A
diagnosis script (DIAGNOSIS.md), not package code; `--finetune.adam_eps` sets the same epsilon.

    ADAM_EPS=1e-3 MUJOCO_GL=egl python eval/results/diffusion_reach/diagnosis/adam_eps.py [fine-tune flags]
"""

import os
import sys

import torch

_Adam = torch.optim.Adam
EPS = float(os.environ["ADAM_EPS"])


class Adam(_Adam):
    def __init__(self, params, lr=1e-3, eps=1e-8, **kw):
        params = list(params)
        is_planner = sum(p.numel() for p in params) > 500_000  # the critic is far smaller
        super().__init__(params, lr=lr, eps=EPS if is_planner else eps, **kw)
        name = "planner" if is_planner else "critic"
        print(f"[adam_eps] {name} eps={EPS if is_planner else eps}", flush=True)


if __name__ == "__main__":  # the env workers (forkserver) import this file again
    torch.optim.Adam = Adam
    from lerobot_sodp.scripts.finetune import main

    sys.argv[0] = "lerobot-sodp-finetune"
    main()
