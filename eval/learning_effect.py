"""The learning effect of SODP fine-tuning: reg=bc vs reg=none from one pre-trained planner.

    .venv/bin/python -m eval.learning_effect --dataset_root=DATA --dataset_repo_id=local/suboptimal \
        --tasks=reach-v3,drawer-close-v3 --output_dir=outputs/learning_effect [--policy_path=CKPT] \
        [--total_env_steps=150000] [-- --finetune.lr=1e-4 ...]

1. Pre-train with lerobot-train on the sub-optimal dataset (skipped with --policy_path).
2. Evaluate the pre-trained planner (deterministic DDIM) on each task; pick the first with 5-70% success.
3. Fine-tune it on that task with reg=bc and with reg=none, same seed and budget, the two runs side by side
   (one core each); anything after `--` is passed to both lerobot-sodp-finetune runs.
4. Print the evaluation success before/after for both and write `results.json`; the claim to check is
   bc >= +25 points.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from eval.runs import BIN, REPO_ROOT, make_finetuner, offline_env

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def pretrained_success(policy_path: Path, task: str, n_episodes: int, seed: int) -> float:
    """The fine-tuner's own deterministic evaluation of the pre-trained planner on `task`."""
    from lerobot_sodp.finetune.trainer import evaluate

    with tempfile.TemporaryDirectory() as tmp:
        trainer = make_finetuner(policy_path, task, Path(tmp) / "probe", seed=seed, n_envs=2, reg="none",
                                 n_eval_episodes=n_episodes, n_init_episodes=0)  # fmt: skip
        try:
            return evaluate(trainer)["eval_success_rate"]
        finally:
            trainer.close()


def pretrain(args, out: Path) -> Path:
    cmd = [
        str(BIN / "lerobot-train"),
        f"--config_path={REPO_ROOT / 'policies' / 'sodp_metaworld_state.json'}",
        f"--dataset.repo_id={args.dataset_repo_id}",
        f"--dataset.root={args.dataset_root}",
        "--policy.device=cpu",
        f"--steps={args.pretrain_steps}",
        "--batch_size=64",
        "--num_workers=2",
        f"--save_freq={args.pretrain_steps}",
        f"--output_dir={out / 'pretrain'}",
    ]
    with open(out / "pretrain.log", "w") as log:
        subprocess.run(
            cmd, stdout=log, stderr=subprocess.STDOUT, env=offline_env(OMP_NUM_THREADS="1"), check=True
        )
    return out / "pretrain" / "checkpoints" / "last" / "pretrained_model"


def main() -> None:
    from lerobot_sodp.envs.metaworld_config import resolve_metaworld_tasks
    from lerobot_sodp.finetune.metrics import read_metrics

    argv = sys.argv[1:]
    extra = argv[argv.index("--") + 1 :] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    ap = argparse.ArgumentParser(
        prog="python -m eval.learning_effect",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--dataset_root")
    ap.add_argument("--dataset_repo_id", default="local/suboptimal")
    ap.add_argument("--policy_path")
    ap.add_argument("--pretrain_steps", type=int, default=5000)
    ap.add_argument("--tasks", default="mt10")
    ap.add_argument("--output_dir", required=True)
    ap.add_argument("--total_env_steps", type=int, default=150_000)
    ap.add_argument("--n_envs", type=int, default=8)
    ap.add_argument("--n_eval_episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1000)
    args = ap.parse_args(argv)
    out = Path(args.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    start = time.time()

    ckpt = Path(args.policy_path) if args.policy_path else pretrain(args, out)
    chosen = None
    for task in resolve_metaworld_tasks(args.tasks):
        rate = pretrained_success(ckpt, task, args.n_eval_episodes, args.seed)
        print(f"pre-trained success on {task}: {100 * rate:.0f}%", flush=True)
        if 0.05 <= rate <= 0.70:
            chosen = (task, rate)
            break
    if chosen is None:
        sys.exit("no task with 5-70% pre-trained success: the planner is too good or too poor for this test")
    task, rate = chosen

    procs = {}
    for reg in ("bc", "none"):
        run = out / f"ft_{task}_{reg}"
        cmd = [
            str(BIN / "lerobot-sodp-finetune"), f"--policy.path={ckpt}", "--env.type=metaworld_state",
            f"--env.task={task}", f"--finetune.n_envs={args.n_envs}",
            f"--finetune.total_env_steps={args.total_env_steps}", f"--finetune.reg={reg}",
            f"--finetune.n_eval_episodes={args.n_eval_episodes}", "--finetune.torch_threads=1",
            "--policy.device=cpu", f"--seed={args.seed}", f"--output_dir={run}", *extra,
        ]  # fmt: skip
        log = open(out / f"ft_{task}_{reg}.log", "w")  # noqa: SIM115 (closed with the process below)
        procs[reg] = (
            subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=offline_env(OMP_NUM_THREADS="1")),
            log,
            run,
        )
    results = {}
    for reg, (proc, log, run) in procs.items():
        code = proc.wait()
        log.close()
        if code != 0:
            sys.exit(f"fine-tune reg={reg} failed (exit {code}); see {log.name}")
        evals = [r for r in read_metrics(run / "metrics.csv") if r["eval_success_rate"] != ""]
        results[reg] = [(int(r["env_steps"]), float(r["eval_success_rate"])) for r in evals]

    summary = {
        "task": task,
        "pretrained_success": rate,
        "n_eval_episodes": args.n_eval_episodes,
        "total_env_steps": args.total_env_steps,
        "extra_args": extra,
        "curves": results,
        "wall_time_min": round((time.time() - start) / 60, 1),
    }
    (out / "results.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(
        f"\ntask {task}: pre-trained deterministic success {100 * rate:.0f}% "
        f"({args.n_eval_episodes} episodes)"
    )
    for reg, curve in results.items():
        final = curve[-1][1] if curve else float("nan")
        best = max(s for _, s in curve) if curve else float("nan")
        print(
            f"reg={reg:5s} final {100 * final:.0f}% (best {100 * best:.0f}%) "
            f"after {curve[-1][0] if curve else 0} "
            f"env steps: {100 * (final - rate):+.0f} points"
        )
        print("  curve (env steps, success):", ", ".join(f"({s}, {100 * v:.0f}%)" for s, v in curve))
    print(f"wall time {summary['wall_time_min']} min")


if __name__ == "__main__":
    main()
