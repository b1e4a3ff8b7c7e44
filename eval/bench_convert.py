"""Converter throughput: `lerobot-sodp-convert`'s fast writer vs LeRobot's add_frame/save_episode path.

Both write the same Meta-World-shaped flat buffer (39-d state, 4-d action, reward, done, success; 500-step
episodes) to a LeRobotDataset v3 in one run, on this machine; prints transitions/s of each and the ratio.

    .venv/bin/python -m eval.bench_convert [--episodes 200] [--baseline_episodes 10]
"""

from __future__ import annotations

import argparse
import platform
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from eval.runs import write_flat_buffer


def bench_fast(buffer: Path, root: Path) -> float:
    from lerobot_sodp.scripts.convert import ConvertConfig, convert

    cfg = ConvertConfig(format="flat", input=str(buffer), repo_id="bench/fast", root=root, progress=False)
    start = time.perf_counter()
    convert(cfg)
    return time.perf_counter() - start


def bench_add_frame(buffer: Path, root: Path, episodes: int, length: int = 500) -> float:
    """The same source through LeRobotDataset.create + add_frame + save_episode (LeRobot's recording path)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_sodp.data.sources.formats import replay_features

    start = time.perf_counter()
    data = np.load(buffer)
    keys = {
        "observation.state": "observations",
        "action": "actions",
        "next.reward": "rewards",
        "next.done": "dones",
        "next.success": "success",
    }
    arrays = {k: data[v][: episodes * length] for k, v in keys.items()}
    arrays["next.done"] = arrays["next.done"].astype(bool)
    arrays["next.success"] = arrays["next.success"].astype(bool)
    ds = LeRobotDataset.create(
        "bench/slow", fps=80, features=replay_features(39, 4, True), root=root, use_videos=False
    )
    for ep in range(episodes):
        for t in range(ep * length, (ep + 1) * length):
            frame = {k: (v[t : t + 1] if v.ndim == 1 else v[t]) for k, v in arrays.items()}
            ds.add_frame({**frame, "task": buffer.stem})
        ds.save_episode()
    ds.finalize()
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(prog="python -m eval.bench_convert", description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=200, help="episodes (x500 steps) for the fast path")
    parser.add_argument("--baseline_episodes", type=int, default=10, help="episodes for the add_frame path")
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_convert_"))
    try:
        buffer = tmp / "reach-v3.npz"
        n_fast = write_flat_buffer(buffer, np.random.default_rng(0), args.episodes * 500, 500)
        fast_s = bench_fast(buffer, tmp / "fast")
        n_slow = args.baseline_episodes * 500
        slow_s = bench_add_frame(buffer, tmp / "slow", args.baseline_episodes)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    fast_rate, slow_rate = n_fast / fast_s, n_slow / slow_s
    print(f"machine: {platform.processor() or platform.machine()}, python {platform.python_version()}")
    print(f"lerobot-sodp-convert (fast writer): {n_fast} transitions in {fast_s:.2f} s = {fast_rate:,.0f}/s")
    print(f"LeRobot add_frame/save_episode:     {n_slow} transitions in {slow_s:.2f} s = {slow_rate:,.0f}/s")
    print(f"speed-up: {fast_rate / slow_rate:.1f}x")


if __name__ == "__main__":
    main()
