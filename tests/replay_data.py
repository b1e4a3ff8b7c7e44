"""Small replay buffers in the source layouts (MTDiff folders, flat npz), with known contents."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def make_episode(rng: np.random.Generator, length: int, *, success: bool = True, done_key: str = "terminals"):
    ep = {
        "observations": rng.normal(size=(length, 39)).astype(np.float32),
        "actions": rng.uniform(-1, 1, size=(length, 4)).astype(np.float32),
        "rewards": rng.normal(size=length).astype(np.float64),
        done_key: (np.arange(length) == length - 1).astype(np.float32),
        "next_observations": rng.normal(size=(length, 39)).astype(np.float32),
    }
    if success:
        ep["success"] = (rng.random(length) < 0.2).astype(np.float32)
    return ep


def write_mtdiff(root: Path, lengths: dict[str, list[int]], seed: int = 0, **kw) -> dict[str, list[dict]]:
    """DIR/<task>/<i>.npz episodes; returns {task: [episode arrays in numeric order]}."""
    rng = np.random.default_rng(seed)
    out = {}
    for task, lens in lengths.items():
        (root / task).mkdir(parents=True, exist_ok=True)
        out[task] = []
        for i, length in enumerate(lens):
            ep = make_episode(rng, length, **kw)
            np.savez_compressed(root / task / f"{i}.npz", **ep)
            out[task].append(ep)
    return out


def write_flat(path: Path, lengths: list[int], seed: int = 0, success: bool = True) -> dict[str, np.ndarray]:
    """One <task>.npz buffer whose episodes have `lengths` (dones=1 at every end); returns its arrays."""
    rng = np.random.default_rng(seed)
    n = sum(lengths)
    ends = np.cumsum(lengths) - 1
    dones = np.zeros(n, dtype=np.float32)
    dones[ends] = 1
    arrays = {
        "observations": rng.normal(size=(n, 39)).astype(np.float32),
        "actions": rng.uniform(-1, 1, size=(n, 4)).astype(np.float32),
        "rewards": rng.normal(size=n).astype(np.float32),
        "dones": dones,
    }
    if success:
        arrays["success"] = (rng.random(n) < 0.3).astype(np.float32)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **arrays)
    return arrays
