"""Long-run memory: RSS of the fine-tuner's learner and env workers over a long `lerobot-sodp-finetune` run.

    python -m eval.bench_longrun_memory [--env=toy|metaworld] [--env_steps=500000] [--policy_path=P]

Starts one fine-tune (8 envs, full 500-step episodes, the default recipe; eval and checkpoints as a long
run makes them) and samples every `--every` seconds the learner's RSS and the summed PSS of its
descendants (env workers, forkserver) from /proc, with the run's env steps from metrics.csv. Prints the
samples and, between the first 10% of the run (buffers filling, first evaluation envs) and its last
iteration (the final save, the workers' shutdown), the growth per 100k env steps of each (least-squares
slope). `toy` (`sodp_toy_target`, 500-step episodes) isolates our own
code; `metaworld` adds MuJoCo and Meta-World (reach-v3). The planner is the kill test's small one
(`eval.runs.build_planner`: 39-d state, 4-d action) unless `--policy_path` is given. A temporary work folder
is removed when the run succeeds; `--work` is kept.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from eval.procs import descendants, pss_mb, rss_mb
from eval.runs import BIN, build_planner, offline_env, work_folder
from lerobot_sodp.finetune.metrics import read_metrics


def env_steps(out: Path) -> int:
    path = out / "metrics.csv"
    try:
        rows = read_metrics(path, complete_only=True) if path.exists() else []
    except (OSError, ValueError):
        return 0
    return int(rows[-1]["env_steps"]) if rows else 0


def slope_per_100k(steps: list[int], values: list[float]) -> float:
    if len(set(steps)) < 2:
        return float("nan")
    return float(np.polyfit(np.asarray(steps, float), np.asarray(values, float), 1)[0]) * 1e5


def main() -> None:
    ap = argparse.ArgumentParser(
        prog="python -m eval.bench_longrun_memory",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--env", choices=("toy", "metaworld"), default="toy")
    ap.add_argument("--env_steps", type=int, default=500_000)
    ap.add_argument("--policy_path", type=Path, default=None)
    ap.add_argument("--every", type=float, default=5.0, help="seconds between samples")
    ap.add_argument("--work", type=Path, default=None)
    args = ap.parse_args()
    with work_folder(args.work, "longrun_memory_") as work:
        samples = sample_run(args, work)
    # after warm-up, and before the last iteration's end (the final save and the shutdown of the workers)
    late = [s for s in samples if 0.1 * args.env_steps <= s[1] < args.env_steps and s[2] > 0]
    steps = [s[1] for s in late]
    learner_slope = slope_per_100k(steps, [s[2] for s in late])
    workers_slope = slope_per_100k(steps, [s[3] for s in late])
    print(
        f"\nafter the first 10% ({len(late)} samples): learner RSS {late[0][2]:.0f} -> {late[-1][2]:.0f} MB, "
        f"{learner_slope:+.1f} MB per 100k env steps; workers PSS {late[0][3]:.0f} -> {late[-1][3]:.0f} MB, "
        f"{workers_slope:+.1f} MB per 100k env steps"
    )


def sample_run(args, work: Path) -> list[tuple[float, int, float, float, int]]:
    """Run the fine-tune under `work`, printing and returning (s, env steps, learner RSS MB, workers PSS MB,
    workers) every `--every` seconds."""
    planner = args.policy_path or build_planner(work)
    out = work / f"ft_{args.env}"
    env = (
        ["--env.type=sodp_toy_target", "--env.episode_length=500", "--env.success_distance=0.3"]
        if args.env == "toy"
        else ["--env.type=metaworld_state", "--env.task=reach-v3"]
    )
    cmd = [
        str(BIN / "lerobot-sodp-finetune"), f"--policy.path={planner}", *env, "--policy.device=cpu",
        f"--finetune.total_env_steps={args.env_steps}", "--finetune.eval_freq=10", "--finetune.save_freq=25",
        "--finetune.torch_threads=1", f"--output_dir={out}",
    ]  # fmt: skip
    print(" ".join(cmd))
    samples = []
    with open(work / "finetune.log", "w") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=offline_env())
        start = time.monotonic()
        print(f"{'s':>6s} {'env steps':>10s} {'learner RSS MB':>15s} {'workers PSS MB':>15s} {'workers':>8s}")
        while proc.poll() is None:
            time.sleep(args.every)
            try:
                kids = descendants(proc.pid)
                learner = rss_mb(proc.pid)
            except (FileNotFoundError, ProcessLookupError):
                break
            workers = sum(pss_mb(k) for k in kids)
            sample = (time.monotonic() - start, env_steps(out), learner, workers, len(kids))
            samples.append(sample)
            print(
                f"{sample[0]:6.0f} {sample[1]:10d} {sample[2]:15.0f} {sample[3]:15.0f} {sample[4]:8d}",
                flush=True,
            )
    if proc.wait() != 0:
        raise SystemExit(f"the fine-tune failed (exit {proc.returncode}); see {work / 'finetune.log'}")
    return samples


if __name__ == "__main__":
    sys.exit(main())
