"""Memory of async env workers, with and without the forkserver preload (lerobot_sodp.envs.vector).

    .venv/bin/python -m eval.bench_env_memory [--env=metaworld_state --task=reach-v3 --n_envs=4]

Each variant runs in a fresh interpreter (a forkserver's preload is fixed when it starts); prints the mean
Rss, Pss and private dirty memory per worker, read from /proc/<pid>/smaps_rollup after a reset, and the ratio.
"""

import argparse
import functools
import json
import os
import subprocess
import sys

from eval.procs import smaps_rollup_kb
from eval.runs import REPO_ROOT

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def env_config(env: str, task: str):
    from lerobot_sodp.envs.adroit_config import AdroitEnvConfig
    from lerobot_sodp.envs.metaworld_config import MetaworldStateEnvConfig

    return {"metaworld_state": MetaworldStateEnvConfig, "adroit": AdroitEnvConfig}[env](task=task)


def measure(env: str, task: str, n_envs: int, preload: bool) -> dict[str, float]:
    """Start n_envs async chunk-env workers as the fine-tuner does (plain: no preload, as before); MB per
    worker."""
    from lerobot_sodp.envs import chunk_env
    from lerobot_sodp.envs.split_calls import SplitVectorEnv
    from lerobot_sodp.envs.vector import make_vector_env

    cfg = env_config(env, task)
    factory = chunk_env.ChunkEnvFactory(functools.partial(cfg.make_single_env, task), 2, 4)
    modules = (chunk_env.__name__, *cfg.worker_modules) if preload else ()
    vec = make_vector_env(factory, n_envs, use_async=True, preload=modules)
    try:
        SplitVectorEnv(vec).reset(list(range(n_envs)), timeout=None)
        totals = {"Rss": 0, "Pss": 0, "Private_Dirty": 0}
        for proc in vec.processes:
            fields = smaps_rollup_kb(proc.pid)
            for key in totals:
                totals[key] += fields[key]
        return {k: v / 1024 / n_envs for k, v in totals.items()}
    finally:
        vec.close()


def main() -> None:
    ap = argparse.ArgumentParser(prog="python -m eval.bench_env_memory")
    ap.add_argument("--env", default="metaworld_state", choices=["metaworld_state", "adroit"])
    ap.add_argument("--task", default="reach-v3")
    ap.add_argument("--n_envs", type=int, default=4)
    ap.add_argument("--child", choices=["plain", "preload"], help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(measure(args.env, args.task, args.n_envs, args.child == "preload")))
        return
    results = {}
    for variant in ("plain", "preload"):
        out = subprocess.run(
            [
                sys.executable,
                "-m",
                __spec__.name,
                f"--env={args.env}",
                f"--task={args.task}",
                f"--n_envs={args.n_envs}",
                f"--child={variant}",
            ],
            capture_output=True,
            text=True,
            check=True,
            cwd=REPO_ROOT,
        )
        results[variant] = json.loads(out.stdout.strip().splitlines()[-1])
    print(f"env={args.env} task={args.task} n_envs={args.n_envs} (MB per worker)")
    for variant, mem in results.items():
        print(f"  {variant:8s} " + "  ".join(f"{k} {v:6.0f}" for k, v in mem.items()))
    ratio = results["plain"]["Private_Dirty"] / results["preload"]["Private_Dirty"]
    print(f"private memory per worker: x{ratio:.1f} less with the forkserver preload")


if __name__ == "__main__":
    main()
