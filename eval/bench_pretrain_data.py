"""Benchmark: SODP pre-training's data path, LeRobotDataset against FastLeRobotDataset (lerobot-sodp-train).

Prints, from one run on one machine:
  1. items/s through LeRobotDataset and through FastLeRobotDataset on the same dataset and windows (a
     demo-sized state dataset written by the converter from generated flat buffers: 39-d state, 4-d action,
     reward/done/success; SODP's default windows, 2 observation and 8 action steps), each fetched as torch's
     DataLoader fetches a batch of 256 (`[ds[i] for i in batch]`, or `ds.__getitems__(batch)`, then
     `default_collate`), in the order lerobot-train's sampler gives, and their ratio;
  2. per batch size, pre-training steps/s of the model alone (LeRobot's `update_policy` on one preprocessed
     batch, as lerobot-train steps it) and end to end (`lerobot-sodp-train`: its own `smp/s` over the last log
     window, i.e. batch / (data_s + updt_s)), their ratio, and the same end to end through `lerobot-train`;
  3. for a large state dataset (`--big_frames`, default 5M frames: MT10-sized, 10 tasks of 500-step
     episodes, converted from generated flat buffers), the time to open it with SODP's windows and the peak
     RSS of a fresh process that opens it and gathers 50 batches (and how much of it came after the
     imports), per storage: memory, mmap building its cache, mmap re-opening it (and LeRobotDataset with
     `--big_lerobot`).

    python -m eval.bench_pretrain_data [--device=cuda] [--num_workers=N] [--threads=N] [--big_frames=0]

The script runs unchanged on a GPU machine (`--device=cuda`). Everything it writes goes to a temporary
folder (or `--work`, kept), the column caches included; a temporary one is removed when the run succeeds.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from eval.runs import BIN, REPO_ROOT, offline_env, work_folder, write_flat_buffer

REPO_ID = "local/bench_pretrain"


def make_dataset(root: Path, frames: int, tasks: int, length: int, seed: int = 0) -> Path:
    """Flat buffers (<task>.npz, as SAC's replay buffers) of `frames` transitions in all -> the converter."""
    from lerobot_sodp.scripts.convert import ConvertConfig, convert

    buffers = root.parent / f"{root.name}_buffers"
    buffers.mkdir(parents=True)
    rng = np.random.default_rng(seed)
    for t in range(tasks):
        write_flat_buffer(buffers / f"task{t:02d}.npz", rng, frames // tasks, length)
    convert(ConvertConfig(format="flat", input=str(buffers), repo_id=REPO_ID, root=root, progress=False))
    shutil.rmtree(buffers)
    return root


def windows(root: Path) -> dict[str, list[float]]:
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.factory import resolve_delta_timestamps

    from lerobot_sodp.configuration_sodp import SODPConfig

    return resolve_delta_timestamps(SODPConfig(), LeRobotDatasetMetadata(REPO_ID, root=root))


def sampler_batches(ds, batch_size: int, n_items: int) -> list[list[int]]:
    """The first `n_items` indices lerobot-train's sampler yields for this dataset, in batches."""
    from lerobot_sodp.configuration_sodp import SODPConfig
    from lerobot_sodp.data.loading.sampler import FastEpisodeAwareSampler

    sampler = FastEpisodeAwareSampler(
        ds.meta.episodes["dataset_from_index"],
        ds.meta.episodes["dataset_to_index"],
        episode_indices_to_use=ds.episodes,
        drop_n_last_frames=SODPConfig().drop_n_last_frames,
        shuffle=True,
        seed=0,
        absolute_to_relative_idx=ds.absolute_to_relative_idx,
    )
    order: list[int] = []
    while len(order) < n_items:
        order += list(sampler)
    order = order[:n_items]
    return [order[i : i + batch_size] for i in range(0, len(order), batch_size)]


def fetch_rate(ds, batches: list[list[int]], batched: bool) -> float:
    """Items/s as the DataLoader's fetcher gets them: one batch at a time, then the default collate."""
    from torch.utils.data import default_collate

    start = time.perf_counter()
    for batch in batches:
        default_collate(ds.__getitems__(batch) if batched else [ds[i] for i in batch])
    return sum(map(len, batches)) / (time.perf_counter() - start)


def bench_items(root: Path, lerobot_items: int, fast_items: int) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from torch.utils.data import default_collate

    from lerobot_sodp.data.loading.dataset import FastLeRobotDataset

    dt = windows(root)
    ref = LeRobotDataset(REPO_ID, root=root, delta_timestamps=dt)
    fast = FastLeRobotDataset(REPO_ID, root=root, delta_timestamps=dt, storage="memory")
    batches = sampler_batches(fast, 256, max(lerobot_items, fast_items))
    want, got = default_collate([ref[i] for i in batches[0]]), default_collate(fast.__getitems__(batches[0]))
    same = all(torch.equal(want[k], got[k]) if k != "task" else want[k] == got[k] for k in want)
    n_ref = max(lerobot_items // 256, 1)
    ref_rate = fetch_rate(ref, batches[:n_ref], batched=False)
    fast_rate = fetch_rate(fast, batches, batched=True)
    print(f"dataset: {len(fast)} frames, {fast.num_episodes} episodes, windows {dt}")
    print(f"first batch of 256 equal in both paths: {same}")
    print(f"LeRobotDataset:     {n_ref * 256:8d} items in batches of 256: {ref_rate:12,.0f} items/s")
    print(f"FastLeRobotDataset: {len(batches) * 256:8d} items in batches of 256: {fast_rate:12,.0f} items/s")
    print(f"ratio: {fast_rate / ref_rate:,.0f}x (goal >= 100x)\n")


def model_only_steps_per_s(root: Path, batch_size: int, steps: int, device: str) -> float:
    """LeRobot's `update_policy` on one batch, preprocessed once: lerobot-train's step without its data."""
    from accelerate import Accelerator
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.policies import make_policy, make_pre_post_processors
    from lerobot.scripts.lerobot_train import update_policy
    from lerobot.utils.logging_utils import AverageMeter, MetricsTracker

    from lerobot_sodp.configuration_sodp import SODPConfig
    from lerobot_sodp.data.loading.dataset import FastLeRobotDataset

    meta = LeRobotDatasetMetadata(REPO_ID, root=root)
    cfg = SODPConfig(device=device, push_to_hub=False)
    policy = make_policy(cfg, ds_meta=meta)
    preprocessor, _ = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    optimizer = cfg.get_optimizer_preset().build(policy.get_optim_params())
    scheduler = cfg.get_scheduler_preset().build(optimizer, steps + 10)
    accelerator = Accelerator(step_scheduler_with_optimizer=False, cpu=device == "cpu")
    policy, optimizer, scheduler = accelerator.prepare(policy, optimizer, scheduler)
    ds = FastLeRobotDataset(REPO_ID, root=root, delta_timestamps=windows(root), storage="memory")
    loader = torch.utils.data.DataLoader(ds, batch_size=batch_size, shuffle=True)
    batch = preprocessor(next(iter(loader)))
    meters = {
        "loss": AverageMeter("loss", ":.3f"),
        "grad_norm": AverageMeter("grdn", ":.3f"),
        "lr": AverageMeter("lr", ":0.1e"),
        "update_s": AverageMeter("updt_s", ":.3f"),
        "dataloading_s": AverageMeter("data_s", ":.3f"),
    }
    tracker = MetricsTracker(batch_size, ds.num_frames, ds.num_episodes, meters, accelerator=accelerator)
    clip = cfg.optimizer_grad_clip_norm

    def step():
        update_policy(
            tracker, policy, batch, optimizer, clip, accelerator=accelerator, lr_scheduler=scheduler
        )

    for _ in range(10):
        step()
    start = time.perf_counter()
    for _ in range(steps):
        step()
    return steps / (time.perf_counter() - start)


def train_steps_per_s(
    command: list[str], root: Path, out: Path, batch_size: int, steps: int, device: str, num_workers: int, env
) -> tuple[float, float]:
    """(steps/s over the last log window from the command's `smp/s`, steps/s over its whole wall time)."""
    args = [
        *command,
        "--policy.type=sodp",
        f"--dataset.repo_id={REPO_ID}",
        f"--dataset.root={root}",
        f"--policy.device={device}",
        "--policy.push_to_hub=false",
        f"--steps={steps}",
        f"--batch_size={batch_size}",
        f"--num_workers={num_workers}",
        "--env_eval_freq=0",
        f"--log_freq={max(steps // 3, 1)}",
        "--save_checkpoint=false",
        f"--output_dir={out}",
    ]
    start = time.perf_counter()
    res = subprocess.run(args, capture_output=True, text=True, env=env, check=False)
    wall = time.perf_counter() - start
    if res.returncode != 0:
        raise RuntimeError(f"{' '.join(command)} failed:\n{res.stderr[-3000:]}")
    rates = re.findall(r"smp/s:(\d+)", res.stdout + res.stderr)
    return int(rates[-1]) / batch_size, steps / wall


def bench_training(root: Path, work: Path, args) -> None:
    env = offline_env(OMP_NUM_THREADS=str(args.threads))
    fast_cmd = [sys.executable, "-m", "lerobot_sodp.scripts.train"]
    lerobot_cmd = [str(BIN / "lerobot-train")]
    print(f"training: device {args.device}, {args.threads} torch thread(s), num_workers={args.num_workers}")
    for batch in args.batch_sizes:
        model = model_only_steps_per_s(root, batch, args.model_steps, args.device)
        e2e, e2e_wall = train_steps_per_s(
            fast_cmd, root, work / f"fast_{batch}", batch, args.steps, args.device, args.num_workers, env
        )
        print(f"batch {batch}: model-only {model:8.1f} steps/s")
        print(
            f"  lerobot-sodp-train end to end {e2e:8.1f} steps/s = {e2e / model:.0%} of model-only "
            f"(goal >= 90%); {e2e_wall:.1f} steps/s over its whole run, start-up included"
        )
        if args.reference_steps:
            ref, _ = train_steps_per_s(
                lerobot_cmd, root, work / f"ref_{batch}", batch, args.reference_steps, args.device,
                args.num_workers, env,
            )  # fmt: skip
            print(f"  lerobot-train      end to end {ref:8.1f} steps/s = {ref / model:.0%} of model-only")
    print()


def probe_open(root: Path, storage: str) -> dict:
    """In this (fresh) process: open with SODP's windows, gather 50 random batches of 256, report."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from torch.utils.data import default_collate

    from lerobot_sodp.data.loading.dataset import FastLeRobotDataset

    dt = windows(root)
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    start = time.perf_counter()
    if storage == "lerobot":
        ds = LeRobotDataset(REPO_ID, root=root, delta_timestamps=dt)
    else:
        ds = FastLeRobotDataset(REPO_ID, root=root, delta_timestamps=dt, storage=storage)
    open_s = time.perf_counter() - start
    rng = np.random.default_rng(0)
    start = time.perf_counter()
    n_batches = 50 if storage != "lerobot" else 2
    for _ in range(n_batches):
        batch = rng.integers(0, len(ds), 256).tolist()
        default_collate(ds.__getitems__(batch) if storage != "lerobot" else [ds[i] for i in batch])
    gather_s = time.perf_counter() - start
    return {
        "frames": len(ds),
        "open_s": open_s,
        "items_per_s": n_batches * 256 / gather_s,
        "rss_before_open_mb": rss_before / 1024,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "columns_mb": ds.columns.nbytes / 2**20 if storage != "lerobot" else float("nan"),
    }


def bench_big(work: Path, args) -> None:
    start = time.perf_counter()
    root = make_dataset(work / "big", args.big_frames, tasks=10, length=500, seed=1)
    print(f"large dataset: {args.big_frames:,} frames (10 tasks, 500-step episodes), converted in "
          f"{time.perf_counter() - start:.0f} s")  # fmt: skip
    cases = ["memory", "mmap", "mmap"] + (["lerobot"] if args.big_lerobot else [])
    labels = ["memory", "mmap (builds its cache)", "mmap (cache built)", "LeRobotDataset"]
    header = ["open s", "peak RSS MB", "of which the dataset", "items/s"]
    print(f"{'storage':26s} {header[0]:>8s} {header[1]:>12s} {header[2]:>21s} {header[3]:>10s}")
    env = offline_env(LEROBOT_SODP_CACHE=str(work / "column_cache"))
    for storage, label in zip(cases, labels):
        res = subprocess.run(
            [sys.executable, "-m", __spec__.name, "--_probe", str(root), storage],
            capture_output=True, text=True, env=env, check=False, cwd=REPO_ROOT,
        )  # fmt: skip
        if res.returncode != 0:
            raise RuntimeError(f"probe {storage} failed:\n{res.stderr[-3000:]}")
        r = json.loads(res.stdout.strip().splitlines()[-1])
        grown = r["peak_rss_mb"] - r["rss_before_open_mb"]
        print(f"{label:26s} {r['open_s']:8.2f} {r['peak_rss_mb']:12.0f} {grown:21.0f} "
              f"{r['items_per_s']:10,.0f}")  # fmt: skip
    print(f"(decoded columns: {r.get('columns_mb', float('nan')):.0f} MB)")


def main() -> None:
    if len(sys.argv) == 4 and sys.argv[1] == "--_probe":
        print(json.dumps(probe_open(Path(sys.argv[2]), sys.argv[3])))
        return
    parser = argparse.ArgumentParser(
        prog="python -m eval.bench_pretrain_data",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--frames", type=int, default=15_000, help="frames of the demo-sized dataset")
    parser.add_argument("--lerobot_items", type=int, default=2_560, help="items fetched from LeRobotDataset")
    parser.add_argument("--fast_items", type=int, default=256_000, help="items fetched from the fast path")
    parser.add_argument("--batch_sizes", type=lambda s: [int(b) for b in s.split(",")], default=[64, 256])
    parser.add_argument("--steps", type=int, default=600, help="lerobot-sodp-train steps per batch size")
    parser.add_argument("--model_steps", type=int, default=200, help="model-only steps per batch size")
    parser.add_argument("--reference_steps", type=int, default=30, help="lerobot-train steps (0: skip)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--num_workers", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch threads, here and in the commands")
    parser.add_argument("--big_frames", type=int, default=5_000_000, help="large dataset frames (0: skip)")
    parser.add_argument("--big_lerobot", action="store_true", help="also open the large one with LeRobot")
    parser.add_argument("--work", type=Path, default=None, help="work folder, kept (default: temporary)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    os.environ["OMP_NUM_THREADS"] = str(args.threads)
    device_name = torch.cuda.get_device_name() if args.device.startswith("cuda") else platform.machine()
    print(f"machine: {device_name}, {os.cpu_count()} cores, python {platform.python_version()}, "
          f"torch {torch.__version__}\n")  # fmt: skip
    with work_folder(args.work, "bench_pretrain_data_") as work:
        os.environ["LEROBOT_SODP_CACHE"] = str(work / "column_cache")
        root = make_dataset(work / "demo", args.frames, tasks=4, length=150)
        bench_items(root, args.lerobot_items, args.fast_items)
        bench_training(root, work, args)
        if args.big_frames:
            bench_big(work, args)


if __name__ == "__main__":
    main()
