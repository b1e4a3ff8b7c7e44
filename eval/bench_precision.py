"""The error bf16 puts into the PPO ratio, on a real planner and real rollouts, against fp32.

    .venv/bin/python -m eval.bench_precision --policy_path=CKPT [--task=reach-v3 --n_envs=8]

One fp32 rollout of the fine-tuner (real observations and denoising chains), then every (chunk, fine-tuned
step) pair's log-probability recomputed under fp32 and under bf16 autocast. Prints the per-dimension
log-ratio error |log pi_bf16 - log pi_fp32| / dims (what the clip range bounds), its mean, 99th percentile and
maximum, against the clip range; and how far from 1 the first epoch's ratios are (the rollout's fp32 old
log-probs against the bf16 update, in another minibatch layout than the rollout's).
"""

import argparse
import os
import tempfile
from pathlib import Path

import torch

from eval.runs import make_finetuner

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def one_rollout(policy_path: str, task: str, n_envs: int, precision: str, out: Path):
    """A fine-tuner at `precision`, one rollout, and every pair of it: (trainer, pairs)."""
    from lerobot_sodp.finetune.storage import RolloutPairs
    from lerobot_sodp.finetune.trainer import rollout

    trainer = make_finetuner(policy_path, task, out, n_envs=n_envs, n_init_episodes=0, eval_freq=-1,
                             precision=precision)  # fmt: skip
    try:
        torch.manual_seed(0)
        rollout(trainer)
    finally:
        trainer.close()
    p = RolloutPairs(trainer.storage, trainer.chain.ft_indices).all()
    return trainer, (p.obs, p.x_t, p.x_next, p.step), p.old_log_probs


def main() -> None:
    ap = argparse.ArgumentParser(prog="python -m eval.bench_precision")
    ap.add_argument("--policy_path", required=True)
    ap.add_argument("--task", default="reach-v3")
    ap.add_argument("--n_envs", type=int, default=8)
    args = ap.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        fp32, pairs, old = one_rollout(args.policy_path, args.task, args.n_envs, "fp32", Path(tmp) / "a")
        bf16, _, _ = one_rollout(args.policy_path, args.task, args.n_envs, "bf16", Path(tmp) / "b")
    scale, clip = fp32.learner.log_prob_scale, fp32.learner.clip_eps
    with torch.no_grad():
        err = (bf16.chain.pair_log_probs(*pairs) - fp32.chain.pair_log_probs(*pairs)).abs() * scale
        obs, x_t, x_next, k = pairs
        perm = torch.randperm(len(k))  # another minibatch layout than the rollout's
        new = bf16.chain.pair_log_probs(
            {key: v[perm] for key, v in obs.items()}, x_t[perm], x_next[perm], k[perm]
        )
    start = ((new - old[perm]) * scale).abs()
    print(
        f"planner {args.policy_path}, {args.task}, {len(k)} (chunk, step) pairs of "
        f"{fp32.chain.num_steps} DDIM steps, {int(1 / scale)} dims per log-prob; "
        f"clip range {clip.min():.3g}-{clip.max():.3g}"
    )
    print(
        f"bf16 vs fp32, same pairs: per-dimension log-ratio error mean {err.mean():.2e}, "
        f"p99 {err.quantile(0.99):.2e}, max {err.max():.2e} "
        f"(max / smallest clip = {err.max() / clip.min():.2f})"
    )
    for step in range(len(clip)):  # the clip range differs per denoising step: the error against each one
        e = err[k == step]
        print(
            f"  fine-tuned step {step} (noisiest first): error mean {e.mean():.2e}, max {e.max():.2e}, "
            f"clip {clip[step]:.3g} (max / clip = {e.max() / clip[step]:.2f})"
        )
    print(
        f"fp32 rollout, bf16 update in another layout: |log ratio| per dimension mean {start.mean():.2e}, "
        f"max {start.max():.2e} (the first epoch's ratios are 1 within {start.max().exp() - 1:.1e})"
    )


if __name__ == "__main__":
    main()
