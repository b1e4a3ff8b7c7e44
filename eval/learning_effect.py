"""The learning effect of SODP fine-tuning, measured (issue 5): reg=bc vs reg=none from one pre-trained
planner.

    .venv/bin/python eval/learning_effect.py --dataset_root=DATA --dataset_repo_id=local/mt10_suboptimal \
        --tasks=mt10 --output_dir=outputs/learning_effect [--policy_path=CKPT] [--total_env_steps=150000]

1. Pre-train with lerobot-train on the sub-optimal dataset (skipped with --policy_path).
2. Evaluate the pre-trained planner (deterministic DDIM) on each task; pick the first with 5-70% success.
3. Fine-tune it on that task with reg=bc and with reg=none (same seed and budget).
4. Print the evaluation success before/after for both; the claim to check is bc >= +25 points.
"""

import argparse
import os
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def pretrained_success(policy_path: Path, task: str, n_episodes: int, seed: int) -> float:
    from lerobot.configs.policies import PreTrainedConfig

    from lerobot_sodp.envs.metaworld_config import MetaworldStateEnvConfig
    from lerobot_sodp.finetune.config import FinetuneConfig, FinetunePipelineConfig
    from lerobot_sodp.finetune.trainer import Finetuner

    policy = PreTrainedConfig.from_pretrained(policy_path, cli_overrides=["--device=cpu"])
    policy.pretrained_path = policy_path
    with tempfile.TemporaryDirectory() as tmp:
        cfg = FinetunePipelineConfig(
            env=MetaworldStateEnvConfig(task=task),
            policy=policy,
            finetune=FinetuneConfig(n_envs=2, reg="none", n_eval_episodes=n_episodes, n_init_episodes=0),
            output_dir=Path(tmp) / "probe",
            seed=seed,
        )
        trainer = Finetuner(cfg)
        try:
            return trainer.evaluate()["eval_success_rate"]
        finally:
            trainer.close()


def main() -> None:
    from helpers import run_cli

    from lerobot_sodp.envs.metaworld_config import resolve_metaworld_tasks
    from lerobot_sodp.finetune.metrics import read_metrics

    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset_root")
    ap.add_argument("--dataset_repo_id", default="local/suboptimal")
    ap.add_argument("--policy_path")
    ap.add_argument("--pretrain_steps", type=int, default=20000)
    ap.add_argument("--tasks", default="mt10")
    ap.add_argument("--output_dir", required=True)
    ap.add_argument("--total_env_steps", type=int, default=150_000)
    ap.add_argument("--n_envs", type=int, default=2)
    ap.add_argument("--n_eval_episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1000)
    args = ap.parse_args()
    out = Path(args.output_dir)

    if args.policy_path:
        ckpt = Path(args.policy_path)
    else:
        res = run_cli(
            [
                "lerobot-train", "--policy.type=sodp", f"--dataset.repo_id={args.dataset_repo_id}",
                f"--dataset.root={args.dataset_root}", "--policy.device=cpu", "--policy.push_to_hub=false",
                f"--steps={args.pretrain_steps}", "--batch_size=256", "--num_workers=0", "--env_eval_freq=0",
                f"--output_dir={out / 'pretrain'}",
            ],
            timeout=10**6,
        )  # fmt: skip
        if res.returncode != 0:
            sys.exit(res.stderr[-3000:])
        ckpt = out / "pretrain" / "checkpoints" / "last" / "pretrained_model"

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

    results = {}
    for reg in ("bc", "none"):
        run = out / f"ft_{task}_{reg}"
        res = run_cli(
            [
                "lerobot-sodp-finetune", f"--policy.path={ckpt}", "--env.type=metaworld_state",
                f"--env.task={task}", f"--finetune.n_envs={args.n_envs}",
                f"--finetune.total_env_steps={args.total_env_steps}", f"--finetune.reg={reg}",
                f"--finetune.n_eval_episodes={args.n_eval_episodes}", "--finetune.eval_freq=10",
                "--policy.device=cpu", f"--seed={args.seed}", f"--output_dir={run}",
            ],
            timeout=10**7,
        )  # fmt: skip
        if res.returncode != 0:
            sys.exit(res.stderr[-3000:])
        evals = [r for r in read_metrics(run / "metrics.csv") if r["eval_success_rate"] != ""]
        results[reg] = [(int(r["env_steps"]), float(r["eval_success_rate"])) for r in evals]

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


if __name__ == "__main__":
    main()
