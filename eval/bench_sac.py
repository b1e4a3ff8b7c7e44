"""Env steps per second of the SAC collector's backends and update ratios, measured in one run.

    python -m eval.bench_sac --task=reach-v3 --steps=2000 --rounds=4

Each setting trains the collector's own SAC (`lerobot_sodp.data.collection.sac`: the recording env, the
collector's network and batch sizes) on full-length episodes. All settings are built and warmed up first
(the uniform-action phase, then some updates: JAX compiles its update step there), then timed in
`--rounds` round-robin rounds of `--steps / --rounds` env steps each, so that a change in what else runs on
the machine falls on every setting alike. Two rates per setting: env steps per CPU-second of this process
(the cost on one core, whatever ran beside it) and per wall-clock second; and each one's ratio to
stable-baselines3 at one update per env step. One thread each, set as the collector's script sets it
(`sac_backends.limit_to_one_cpu_thread`: torch's thread count; XLA without its thread pool).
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


def warmed_up_model(task: str, setting: Setting, budget: int, learning_starts: int, warmup: int):
    """The collector's SAC on `task`, past its uniform-action phase and `warmup` env steps of updates."""
    from lerobot_sodp.data.collection.sac import FlatStateEnv, SACSettings, _new_model, _quiet
    from lerobot_sodp.envs.metaworld_config import MetaworldStateEnvConfig

    env = FlatStateEnv(MetaworldStateEnvConfig(task=task).make_single_env(terminate_on_success=False))
    settings = SACSettings(
        backend=setting.backend,
        train_freq=setting.train_freq,
        gradient_steps=setting.gradient_steps,
        learning_starts=learning_starts,
    )
    model = _new_model(env, settings, learning_starts + warmup + budget, seed=0)
    _quiet(model)
    model.learn(total_timesteps=learning_starts + warmup)
    return model


def timed_round(model, steps: int) -> tuple[float, float]:
    """CPU seconds and wall seconds of `steps` more env steps of training."""
    cpu, wall = time.process_time(), time.perf_counter()
    model.learn(total_timesteps=steps, reset_num_timesteps=False)
    return time.process_time() - cpu, time.perf_counter() - wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="reach-v3")
    ap.add_argument("--steps", type=int, default=2000, help="timed env steps per setting")
    ap.add_argument("--learning_starts", type=int, default=1000)
    ap.add_argument("--warmup", type=int, default=400, help="env steps with updates before the timing")
    ap.add_argument("--rounds", type=int, default=4, help="round-robin rounds the timed steps are split in")
    args = ap.parse_args()
    chunk = args.steps // args.rounds
    for setting in SETTINGS:  # a multiple of every train_freq: no setting overshoots its budget
        if chunk % setting.train_freq or args.warmup % setting.train_freq or args.steps % args.rounds:
            raise SystemExit(f"--steps/--rounds and --warmup must be multiples of {setting.train_freq}")
    from lerobot_sodp.data.collection.sac_backends import limit_to_one_cpu_thread

    for backend in {s.backend for s in SETTINGS}:
        limit_to_one_cpu_thread(backend)
    models = {
        s: warmed_up_model(args.task, s, args.steps, args.learning_starts, args.warmup) for s in SETTINGS
    }
    cpu = dict.fromkeys(SETTINGS, 0.0)
    wall = dict.fromkeys(SETTINGS, 0.0)
    for r in range(args.rounds):
        for setting, model in models.items():
            c, w = timed_round(model, chunk)
            cpu[setting] += c
            wall[setting] += w
            print(
                f"round {r + 1}: {setting.label}: {chunk / c:.1f} per CPU-s, {chunk / w:.1f} per s",
                flush=True,
            )
    base = SETTINGS[0]
    print(
        f"\n{args.task}, {args.steps} timed env steps per setting in {args.rounds} rounds, after "
        f"{args.learning_starts} uniform-action and {args.warmup} warm-up steps\n"
    )
    print("| setting | env steps / CPU-s | x sb3 UTD 1 | env steps / wall-s | x sb3 UTD 1 |")
    print("|---|---:|---:|---:|---:|")
    for setting in SETTINGS:
        per_cpu, per_wall = args.steps / cpu[setting], args.steps / wall[setting]
        print(
            f"| {setting.label} | {per_cpu:.1f} | {per_cpu * cpu[base] / args.steps:.2f} | {per_wall:.1f} | "
            f"{per_wall * wall[base] / args.steps:.2f} |"
        )


if __name__ == "__main__":
    main()
