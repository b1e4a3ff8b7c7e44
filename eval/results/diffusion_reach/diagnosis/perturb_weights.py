"""Copies a DiffusionPolicy checkpoint with every weight moved by delta times a random sign (the size of
Adam's first steps whatever the gradient, in no direction), to measure how sensitive the policy is to
incoherent weight changes. A diagnosis script (DIAGNOSIS.md), not package code; its lerobot-eval runs:
`perturb_full.txt`.

    python eval/results/diffusion_reach/diagnosis/perturb_weights.py CHECKPOINT OUT DELTA SEED
"""

import shutil
import sys
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

src, dst, delta, seed = Path(sys.argv[1]), Path(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])
shutil.copytree(src, dst, dirs_exist_ok=True)
state = load_file(src / "model.safetensors")
g = torch.Generator().manual_seed(seed)
n = 0
for k, v in state.items():
    if v.is_floating_point():
        state[k] = v + delta * torch.sign(torch.randn(v.shape, generator=g))
        n += v.numel()
save_file(state, dst / "model.safetensors")
print(f"{dst}: {n} parameters moved by +-{delta}")
