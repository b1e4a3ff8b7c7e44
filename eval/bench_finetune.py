"""Fine-tune throughput vs raw env throughput on the same envs (goal: >= 50%).

    .venv/bin/python -m eval.bench_finetune --policy_path=CKPT [--task=reach-v3 --n_envs=8 --iterations=1]
        [--repeats=3] [--previous] [--split_state]

`--split_state` runs the env with `--env.split_state=true`, the observations of a LeRobot DiffusionPolicy
(`--policy_path` to a `type: diffusion` checkpoint).

`--previous` also measures, in the same run and on the same machine, the fine-tuner at its earlier compute
settings (the planner's own 10 DDIM steps, fp32, 10 epochs, minibatches of 250 chunks x 10 steps), so the
printed speed-up compares like with like.

Raw: random actions through the same chunked AsyncVectorEnv (one IPC per chunk, as the fine-tuner uses).
Fine-tune: full iterations of the trainer at its defaults (rollout with chain recording, GAE, PPO + BC +
critic update), in the steady state: no seeding, no critic warm-up, and a target buffer filled from one
untimed rollout so that the BC term costs what it costs in a run.
"""

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from eval.runs import make_finetuner

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def measure(trainer, args) -> tuple[float, float, float, float, int]:
    """One raw measurement then `args.iterations` fine-tune iterations on the same envs:
    (raw steps/s, fine-tune steps/s, rollout s, update s, fine-tune env steps)."""
    from lerobot_sodp.finetune.trainer import compute_advantages, rollout, update_step, update_threads

    envs = trainer.train_env
    chunk_shape = envs.single_action_space.shape
    rng = np.random.default_rng(0)
    for vec, sl in zip(envs.groups, envs.slices, strict=True):
        vec.reset(list(range(args.n_envs))[sl], None)
    steps, t0 = 0, time.perf_counter()
    for _ in range(trainer.n_steps * args.iterations):  # every env stepping at once
        for vec in envs.groups:
            actions = rng.uniform(-1, 1, size=(vec.num_envs, *chunk_shape)).astype(np.float32)
            vec.step_async(actions)
        for vec in envs.groups:
            steps += int(np.sum(vec.step_wait(None)[4]["chunk_env_steps"]))
    raw = steps / (time.perf_counter() - t0)

    if trainer.target is not None and len(trainer.target) == 0:  # BC needs pairs to train on
        rollout(trainer)
        st = trainer.storage
        for e in range(st.rewards.shape[1]):
            trainer.target.add_episode(
                trainer.tasks[0], {k: v[:, e] for k, v in st.obs.items()}, st.chains[:, e, -1]
            )
    steps, t_roll, t_upd = 0, 0.0, 0.0
    for _ in range(args.iterations):
        t0 = time.perf_counter()
        rollout(trainer)
        t1 = time.perf_counter()
        adv, ret, _ = compute_advantages(trainer)
        with update_threads(args.update_threads):
            update_step(trainer, adv, ret)
        t_upd += time.perf_counter() - t1
        t_roll += t1 - t0
        steps += int(trainer.storage.env_steps.sum())
    return raw, steps / (t_roll + t_upd), t_roll, t_upd, steps


def main() -> None:
    ap = argparse.ArgumentParser(prog="python -m eval.bench_finetune")
    ap.add_argument("--policy_path", required=True)
    ap.add_argument("--task", default="reach-v3")
    ap.add_argument("--n_envs", type=int, default=8)
    ap.add_argument("--iterations", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=1, help="measure raw and fine-tune this many times")
    ap.add_argument("--device", default="cpu", help="learner device (cuda: sampler and update on a GPU)")
    ap.add_argument("--torch_threads", type=int, default=1)
    ap.add_argument("--ft_denoising_steps", type=int, default=None, help="None = the fine-tuner's default")
    ap.add_argument("--update_epochs", type=int, default=None, help="None = the fine-tuner's default")
    ap.add_argument("--update_threads", type=int, default=None, help="None = --torch_threads")
    ap.add_argument("--env_groups", type=int, default=None, help="None = the fine-tuner's default")
    ap.add_argument("--minibatch_size", type=int, default=None, help="None = the fine-tuner's default")
    ap.add_argument("--ddim_steps", type=int, default=None, help="None = the fine-tuner's default")
    ap.add_argument("--precision", default=None, help="auto|fp32|bf16; None = the fine-tuner's default")
    ap.add_argument("--previous", action="store_true", help="also measure the earlier compute settings")
    ap.add_argument("--split_state", action="store_true", help="--env.split_state=true (a DiffusionPolicy)")
    args = ap.parse_args()
    settings = {"current": {}}
    if args.previous:
        settings["previous"] = dict(ddim_steps=None, precision="fp32", update_epochs=10, minibatch_size=2500)
    summary = {name: run(args, overrides) for name, overrides in settings.items()}
    if args.previous:
        (cur_ft, cur_upd), (prev_ft, prev_upd) = summary["current"], summary["previous"]
        print(
            f"current vs previous settings, same run: fine-tune env steps/s x{cur_ft / prev_ft:.2f}, "
            f"update time per 4000 env steps x{prev_upd / cur_upd:.2f} less"
        )


def cli_settings(args) -> dict:
    """The fine-tune settings given on the command line (the rest are the fine-tuner's defaults)."""
    names = ("ft_denoising_steps", "update_epochs", "update_threads", "env_groups", "minibatch_size",
             "ddim_steps", "precision")  # fmt: skip
    return {k: getattr(args, k) for k in names if getattr(args, k) is not None}


def run(args, overrides: dict) -> tuple[float, float]:
    """Measure one setting; returns (median fine-tune env steps/s, median update s per 4000 env steps)."""
    torch.set_num_threads(args.torch_threads)
    with tempfile.TemporaryDirectory() as tmp:
        trainer = make_finetuner(
            args.policy_path,
            args.task,
            Path(tmp) / "run",
            device=args.device,
            n_envs=args.n_envs,
            n_init_episodes=0,
            critic_warmup_iterations=0,
            eval_freq=-1,
            save_freq=0,
            torch_threads=args.torch_threads,
            split_state=args.split_state,
            **{**cli_settings(args), **overrides},
        )
        try:
            results = [measure(trainer, args) for _ in range(args.repeats)]
        finally:
            trainer.close()
    cfg = trainer.cfg
    f = cfg.finetune
    print(
        f"[{'previous' if overrides else 'current'} settings] task={args.task} device={args.device} "
        f"n_envs={args.n_envs} iterations={args.iterations} torch_threads={args.torch_threads} "
        f"ddim_steps={cfg.policy.num_inference_steps} precision={trainer.precision} "
        f"ft_denoising_steps={f.ft_denoising_steps} update_epochs={f.update_epochs} "
        f"update_threads={args.update_threads} env_groups={f.env_groups} "
        f"minibatch_size={f.minibatch_size} pairs"
    )
    for i, (raw, ft, t_roll, t_upd, steps) in enumerate(results):
        print(f"repeat {i}:")
        print(f"  raw env steps/s (random actions, same chunked async envs): {raw:.0f}")
        print(f"  fine-tune env steps/s (rollout + update):                  {ft:.0f}")
        print(
            f"    rollout {t_roll:.2f} s, update {t_upd:.2f} s, {steps} env steps; per 4000 env steps: "
            f"update {4000 * t_upd / steps:.2f} s = {t_upd / t_roll:.2f}x the rollout"
        )
        print(f"  ratio: {100 * ft / raw:.0f}%")
    ratios = [100 * ft / raw for raw, ft, *_ in results]
    print(
        f"ratio over {len(ratios)} repeat(s): median {np.median(ratios):.0f}%, "
        f"min {min(ratios):.0f}%, max {max(ratios):.0f}% (goal >= 50%)"
    )
    sys.stdout.flush()
    return (
        float(np.median([ft for _, ft, *_ in results])),
        float(np.median([4000 * t_upd / steps for *_, t_upd, steps in results])),
    )


if __name__ == "__main__":
    main()
