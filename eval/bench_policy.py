"""Benchmark: SODPPolicy vs LeRobot's DiffusionPolicy at a matched UNet size, and lerobot-train's data share.

Prints, from one run on one machine:
  1. train samples/s and select_action latency (ms per executed action, batch 1, one thread) of SODP's UNet
     and of LeRobot's DiffusionPolicy with the same UNet widths, horizon, observation window and DDIM steps,
     as ratios;
  2. the same two numbers for SODP's default (CPU) config, against the <= 2 ms per action goal;
  3. end-to-end lerobot-train steps/s (its own data_s + updt_s log) beside model-only steps/s for the same
     batch.

    python -m eval.bench_policy [--quick] [--device=cuda]
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from lerobot.configs import FeatureType, PolicyFeature

from eval.runs import BIN, offline_env
from lerobot_sodp.configuration_sodp import SODPConfig
from lerobot_sodp.constants import ACTION, OBS_ENV_STATE, OBS_STATE
from lerobot_sodp.modeling_sodp import SODPPolicy

OBS_DIM, ACT_DIM = 39, 4
MATCHED = {
    "horizon": 8,
    "n_obs_steps": 2,
    "n_action_steps": 4,
    "down_dims": (128, 256, 384),
    "kernel_size": 5,
}
# Where the policies run (--device); the timings synchronise with it.
DEVICE = "cpu"


def sync() -> None:
    if DEVICE.startswith("cuda"):
        torch.cuda.synchronize()


def features(with_env_state: bool) -> tuple[dict, dict]:
    inputs = {OBS_STATE: PolicyFeature(type=FeatureType.STATE, shape=(OBS_DIM,))}
    if with_env_state:  # LeRobot's DiffusionPolicy refuses state-only inputs
        inputs[OBS_ENV_STATE] = PolicyFeature(type=FeatureType.ENV, shape=(OBS_DIM,))
    return inputs, {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(ACT_DIM,))}


def make_dp():
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    inputs, outputs = features(True)
    cfg = DiffusionConfig(
        device=DEVICE,
        input_features=inputs,
        output_features=outputs,
        noise_scheduler_type="DDIM",
        num_train_timesteps=100,
        num_inference_steps=10,
        diffusion_step_embed_dim=128,
        **MATCHED,
    )
    return DiffusionPolicy(cfg).to(DEVICE)


def make_sodp(matched: bool):
    inputs, outputs = features(matched)
    # Encoders output 39 per state, so the UNet sees the same 156-d condition as DP and has its exact size.
    extra = {"denoiser": "unet", "state_encoder_dims": (64, OBS_DIM), **MATCHED} if matched else {}
    cfg = SODPConfig(device=DEVICE, input_features=inputs, output_features=outputs, **extra)
    return SODPPolicy(cfg).to(DEVICE)


def train_samples_per_s(policy, batch_size: int, iters: int) -> float:
    cfg = policy.config
    batch = {k: torch.randn(batch_size, cfg.n_obs_steps, OBS_DIM) for k in cfg.input_features}
    batch[ACTION] = torch.rand(batch_size, cfg.horizon, ACT_DIM) * 2 - 1
    batch["action_is_pad"] = torch.zeros(batch_size, cfg.horizon, dtype=torch.bool)
    batch = {k: v.to(DEVICE) for k, v in batch.items()}
    policy.train()
    opt = torch.optim.AdamW(policy.get_optim_params(), lr=1e-4)

    def step():
        loss, _ = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()

    for _ in range(3):
        step()
    sync()
    start = time.perf_counter()
    for _ in range(iters):
        step()
    sync()
    return batch_size * iters / (time.perf_counter() - start)


@torch.no_grad()
def ms_per_action(policy, n_actions: int) -> float:
    policy.eval()
    policy.reset()
    obs = {k: torch.randn(1, OBS_DIM, device=DEVICE) for k in policy.config.input_features}
    for _ in range(2 * policy.config.n_action_steps):
        policy.select_action(obs)
    sync()
    start = time.perf_counter()
    for _ in range(n_actions):
        policy.select_action(obs)
    sync()
    return (time.perf_counter() - start) / n_actions * 1e3


def write_bench_dataset(root: Path, n_episodes: int, length: int) -> None:
    from lerobot_sodp.data.writing.writer import Episode, write_dataset

    rng = np.random.default_rng(0)
    feats = {
        OBS_STATE: {"dtype": "float32", "shape": (OBS_DIM,), "names": None},
        ACTION: {"dtype": "float32", "shape": (ACT_DIM,), "names": None},
    }
    episodes = [
        Episode(
            frames={
                OBS_STATE: rng.normal(size=(length, OBS_DIM)).astype(np.float32),
                ACTION: rng.uniform(-1, 1, size=(length, ACT_DIM)).astype(np.float32),
            },
            task="bench",
        )
        for _ in range(n_episodes)
    ]
    write_dataset(episodes, repo_id="local/bench", root=root, fps=80, features=feats)


def lerobot_train_step_times(root: Path, out: Path, batch_size: int, steps: int) -> tuple[float, float]:
    """(data_s, updt_s) per step from lerobot-train's own last log line."""
    env = offline_env(OMP_NUM_THREADS="1")
    args = [
        str(BIN / "lerobot-train"),
        "--policy.type=sodp",
        "--dataset.repo_id=local/bench",
        f"--dataset.root={root}",
        f"--policy.device={DEVICE}",
        "--policy.push_to_hub=false",
        f"--steps={steps}",
        f"--batch_size={batch_size}",
        "--num_workers=0",
        "--env_eval_freq=0",
        f"--log_freq={steps // 2}",
        "--save_checkpoint=false",
        f"--output_dir={out}",
    ]
    res = subprocess.run(args, capture_output=True, text=True, env=env, check=False)
    if res.returncode != 0:
        raise RuntimeError(f"lerobot-train failed:\n{res.stderr[-2000:]}")
    lines = re.findall(r"updt_s:([\d.]+) data_s:([\d.]+)", res.stdout + res.stderr)
    updt, data = (float(x) for x in lines[-1])
    return data, updt


def main() -> None:
    parser = argparse.ArgumentParser(
        prog="python -m eval.bench_policy",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--quick", action="store_true", help="fewer iterations (a smoke run)")
    parser.add_argument("--device", default="cpu", help="where the policies run (cpu, cuda)")
    args = parser.parse_args()
    global DEVICE
    DEVICE = args.device
    iters, n_actions, batch = (5, 40, 64) if args.quick else (30, 400, 64)
    torch.set_num_threads(1)
    torch.manual_seed(0)
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"torch {torch.__version__}"
    )
    print(f"device {DEVICE}, one CPU thread; batch {batch} for training, batch 1 for select_action\n")

    sodp_u, dp = make_sodp(matched=True), make_dp()
    n_params = sum(p.numel() for p in sodp_u.model.parameters())
    n_params_dp = sum(p.numel() for p in dp.diffusion.parameters())
    rows = {
        "SODP (unet, matched)": (train_samples_per_s(sodp_u, batch, iters), ms_per_action(sodp_u, n_actions)),
        "LeRobot DiffusionPolicy": (train_samples_per_s(dp, batch, iters), ms_per_action(dp, n_actions)),
    }
    print(
        f"matched UNet down_dims={MATCHED['down_dims']}: "
        f"SODP {n_params / 1e6:.1f}M params, DP {n_params_dp / 1e6:.1f}M"
    )
    print(f"{'policy':28s} {'train samples/s':>16s} {'ms/action':>10s}")
    for name, (sps, ms) in rows.items():
        print(f"{name:28s} {sps:16.0f} {ms:10.2f}")
    (s_sps, s_ms), (d_sps, d_ms) = rows.values()
    print(f"ratio SODP/DP: train throughput x{s_sps / d_sps:.2f}, select_action speed x{d_ms / s_ms:.2f}\n")

    sodp_d = make_sodp(matched=False)
    d_params = sum(p.numel() for p in sodp_d.model.parameters())
    sps_default, ms_default = train_samples_per_s(sodp_d, batch, iters), ms_per_action(sodp_d, n_actions)
    verdict = "meets" if ms_default <= 2.0 else "misses"
    print(
        f"SODP default ({sodp_d.config.denoiser}, {d_params / 1e6:.2f}M params): "
        f"{sps_default:.0f} train samples/s,"
    )
    print(f"  {ms_default:.2f} ms per executed action ({verdict} the <= 2 ms goal)\n")

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "ds"
        write_bench_dataset(root, n_episodes=20, length=200)
        data_s, updt_s = lerobot_train_step_times(
            root, Path(tmp) / "out", batch, steps=20 if args.quick else 100
        )
    e2e = 1.0 / (data_s + updt_s)
    model_only = sps_default / batch
    print(f"lerobot-train end to end (default config, batch {batch}, num_workers=0): {e2e:.1f} steps/s")
    print(
        f"  data_s {data_s * 1e3:.0f} ms + updt_s {updt_s * 1e3:.0f} ms per step; "
        f"data loading share {data_s / (data_s + updt_s):.0%}"
    )
    print(
        f"model-only (same batch): {model_only:.1f} steps/s -> "
        f"end-to-end is {e2e / model_only:.0%} of model-only"
    )


if __name__ == "__main__":
    main()
