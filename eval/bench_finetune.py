"""Fine-tune throughput vs raw env throughput on the same envs (issue 5 goal: >= 50%).

    .venv/bin/python eval/bench_finetune.py --policy_path=CKPT [--task=reach-v3 --n_envs=8 --iterations=1]
        [--repeats=3]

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

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def measure(trainer, args) -> tuple[float, float, float, float, int]:
    """One raw measurement then `args.iterations` fine-tune iterations on the same envs:
    (raw steps/s, fine-tune steps/s, rollout s, update s, fine-tune env steps)."""
    from lerobot_sodp.finetune.rollout import vec_reset, vec_step_async, vec_step_wait
    from lerobot_sodp.finetune.trainer import update_threads

    envs = trainer.train_env
    chunk_shape = envs.single_action_space.shape
    rng = np.random.default_rng(0)
    for vec, sl in zip(envs.groups, envs.slices, strict=True):
        vec_reset(vec, list(range(args.n_envs))[sl], None)
    steps, t0 = 0, time.perf_counter()
    for _ in range(trainer.n_steps * args.iterations):  # every env stepping at once
        for vec in envs.groups:
            actions = rng.uniform(-1, 1, size=(vec.num_envs, *chunk_shape)).astype(np.float32)
            vec_step_async(vec, actions)
        for vec in envs.groups:
            steps += int(np.sum(vec_step_wait(vec, None)[4]["chunk_env_steps"]))
    raw = steps / (time.perf_counter() - t0)

    if trainer.target is not None and len(trainer.target) == 0:  # BC needs pairs to train on
        trainer.rollout()
        st = trainer.storage
        for e in range(st.rewards.shape[1]):
            trainer.target.add_episode(
                trainer.tasks[0], {k: v[:, e] for k, v in st.obs.items()}, st.chains[:, e, -1]
            )
    steps, t_roll, t_upd = 0, 0.0, 0.0
    for _ in range(args.iterations):
        t0 = time.perf_counter()
        trainer.rollout()
        t1 = time.perf_counter()
        adv, ret, _ = trainer.advantages(trainer.storage)
        with update_threads(args.update_threads):
            trainer.update(trainer.storage, adv, ret)
        t_upd += time.perf_counter() - t1
        t_roll += t1 - t0
        steps += int(trainer.storage.env_steps.sum())
    return raw, steps / (t_roll + t_upd), t_roll, t_upd, steps


def main() -> None:
    ap = argparse.ArgumentParser()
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
    args = ap.parse_args()

    from lerobot.configs.policies import PreTrainedConfig

    import lerobot_sodp  # noqa: F401
    from lerobot_sodp.envs.metaworld_config import MetaworldStateEnvConfig
    from lerobot_sodp.finetune.config import FinetuneConfig, FinetunePipelineConfig
    from lerobot_sodp.finetune.trainer import Finetuner

    torch.set_num_threads(args.torch_threads)
    policy = PreTrainedConfig.from_pretrained(args.policy_path, cli_overrides=[f"--device={args.device}"])
    policy.pretrained_path = Path(args.policy_path)
    with tempfile.TemporaryDirectory() as tmp:
        cfg = FinetunePipelineConfig(
            env=MetaworldStateEnvConfig(task=args.task),
            policy=policy,
            finetune=FinetuneConfig(
                n_envs=args.n_envs,
                n_init_episodes=0,
                critic_warmup_iterations=0,
                eval_freq=-1,
                save_freq=0,
                torch_threads=args.torch_threads,
                **{
                    k: v
                    for k, v in (
                        ("ft_denoising_steps", args.ft_denoising_steps),
                        ("update_epochs", args.update_epochs),
                        ("update_threads", args.update_threads),
                        ("env_groups", args.env_groups),
                        ("minibatch_size", args.minibatch_size),
                    )
                    if v is not None
                },
            ),
            output_dir=Path(tmp) / "run",
        )
        trainer = Finetuner(cfg)
        try:
            results = [measure(trainer, args) for _ in range(args.repeats)]
        finally:
            trainer.close()
    print(
        f"task={args.task} device={args.device} n_envs={args.n_envs} iterations={args.iterations} "
        f"torch_threads={args.torch_threads} ft_denoising_steps={cfg.finetune.ft_denoising_steps} "
        f"update_epochs={cfg.finetune.update_epochs} update_threads={args.update_threads} "
        f"env_groups={cfg.finetune.env_groups} minibatch_size={cfg.finetune.minibatch_size}"
    )
    for i, (raw, ft, t_roll, t_upd, steps) in enumerate(results):
        print(f"repeat {i}:")
        print(f"  raw env steps/s (random actions, same chunked async envs): {raw:.0f}")
        print(f"  fine-tune env steps/s (rollout + update):                  {ft:.0f}")
        print(f"    rollout {t_roll:.1f} s, update {t_upd:.1f} s, {steps} env steps")
        print(f"  ratio: {100 * ft / raw:.0f}%")
    ratios = [100 * ft / raw for raw, ft, *_ in results]
    print(
        f"ratio over {len(ratios)} repeat(s): median {np.median(ratios):.0f}%, "
        f"min {min(ratios):.0f}%, max {max(ratios):.0f}% (goal >= 50%)"
    )
    sys.stdout.flush()


if __name__ == "__main__":
    main()
