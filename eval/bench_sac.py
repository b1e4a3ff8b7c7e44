"""Env steps per second of the SAC collector's backends and update ratios, measured in one run.

    python -m eval.bench_sac --task=reach-v3 --steps=2000

Each setting trains the collector's own SAC (`lerobot_sodp.data.collection.sac`, the recording env, the
collector's network and batch sizes) on full-length episodes: first a warm-up through the uniform-action
phase and some updates (JAX compiles its update step there), then `--steps` timed env steps. The table gives
each setting's env steps/s and its ratio to stable-baselines3 at one update per env step. One thread each
(torch.set_num_threads(1); XLA without its thread pool), run one after another in this process.
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import dataclass

os.environ.setdefault("MUJOCO_GL", "egl")


@dataclass(frozen=True)
class Setting:
    backend: str
    train_freq: int
    gradient_steps: int = 1

    @property
    def label(self) -> str:
        ratio = self.gradient_steps / self.train_freq
        label = f"{self.backend} train_freq={self.train_freq}"
        return label + f" gradient_steps={self.gradient_steps} (UTD {ratio:g})"


SETTINGS = (Setting("sb3", 1), Setting("sbx", 1), Setting("sbx", 2), Setting("sbx", 4))


def env_steps_per_second(task: str, setting: Setting, steps: int, learning_starts: int, warmup: int) -> float:
    from lerobot_sodp.data.collection.sac import FlatStateEnv, SACSettings, _new_model, _quiet
    from lerobot_sodp.envs.metaworld_config import MetaworldStateEnvConfig

    env = FlatStateEnv(MetaworldStateEnvConfig(task=task).make_single_env(terminate_on_success=False))
    settings = SACSettings(
        backend=setting.backend,
        train_freq=setting.train_freq,
        gradient_steps=setting.gradient_steps,
        learning_starts=learning_starts,
    )
    model = _new_model(env, settings, learning_starts + warmup + steps, seed=0)
    _quiet(model)
    model.learn(total_timesteps=learning_starts + warmup)
    start = time.perf_counter()
    model.learn(total_timesteps=steps, reset_num_timesteps=False)
    elapsed = time.perf_counter() - start
    env.close()
    return steps / elapsed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="reach-v3")
    ap.add_argument("--steps", type=int, default=2000, help="timed env steps per setting")
    ap.add_argument("--learning_starts", type=int, default=1000)
    ap.add_argument("--warmup", type=int, default=400, help="env steps with updates before the timing")
    args = ap.parse_args()
    for setting in SETTINGS:  # a multiple of every train_freq: no setting overshoots its budget
        if (args.steps % setting.train_freq) or (args.warmup % setting.train_freq):
            raise SystemExit(f"--steps and --warmup must be multiples of {setting.train_freq}")
    rates = {}
    for setting in SETTINGS:
        rates[setting] = env_steps_per_second(
            args.task, setting, args.steps, args.learning_starts, args.warmup
        )
        print(f"{setting.label}: {rates[setting]:.1f} env steps/s", flush=True)
    base = rates[SETTINGS[0]]
    print(f"\n{args.task}, {args.steps} timed env steps per setting after {args.warmup} warm-up steps\n")
    print("| setting | env steps/s | x sb3 UTD 1 |\n|---|---:|---:|")
    for setting, rate in rates.items():
        print(f"| {setting.label} | {rate:.1f} | {rate / base:.2f} |")


if __name__ == "__main__":
    main()
