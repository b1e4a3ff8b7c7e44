"""Point-cloud Adroit throughput: env steps/s with and without point clouds, and the encoder's forward time.

    python -m eval.bench_pointcloud                      # door, hammer, pen on one core, 84x84, 512 points
    python -m eval.bench_pointcloud --tasks door --steps 1000 --cores 2

The goal is >= 150 point-cloud env steps/s on one core at 84x84 and 512 points. The run is pinned
to `--cores` CPU cores (Mesa's software GL included) and torch to as many threads; on one core Mesa's
llvmpipe renders in the calling thread (LP_NUM_THREADS=0) instead of handing tiles to a worker thread.
Random actions; an episode ends at the env's limit or success and is reset. The per-stage times split
one step's point cloud into depth rendering, back-projection + crop, and farthest-point sampling.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")


def env_steps_per_second(task: str, steps: int, pointcloud: bool, args) -> float:
    from lerobot_sodp.envs.adroit import AdroitPointCloudEnv
    from lerobot_sodp.envs.adroit_config import AdroitEnvConfig

    cfg = AdroitEnvConfig(task=task, image_width=args.size, image_height=args.size, n_points=args.n_points)
    low, high = cfg.crop_box(task)
    env = AdroitPointCloudEnv(task, crop_low=low, crop_high=high, pointcloud=pointcloud, **_kwargs(cfg))
    try:
        env.reset(seed=0)
        env.action_space.seed(0)
        for _ in range(20):  # warm-up: GL context, open3d import
            env.step(env.action_space.sample())
        start = time.perf_counter()
        for _ in range(steps):
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            if terminated or truncated:
                env.reset()
        return steps / (time.perf_counter() - start)
    finally:
        env.close()


def _kwargs(cfg) -> dict:
    return {k: v for k, v in cfg.gym_kwargs.items() if k not in ("crop_low", "crop_high")}


def stage_times_ms(task: str, args, repeats: int = 100) -> dict[str, float]:
    """Mean milliseconds per frame of each point-cloud stage, and the points left after the crop."""
    from lerobot_sodp.envs.adroit_config import AdroitEnvConfig
    from lerobot_sodp.envs.pointcloud import crop_mask, depth_to_world_points, farthest_point_sample

    cfg = AdroitEnvConfig(task=task, image_width=args.size, image_height=args.size, n_points=args.n_points)
    env = cfg.make_single_env()
    try:
        env.reset(seed=0)
        cam, data = env.camera, env.sim.data
        times = {"depth render": 0.0, "back-project + crop": 0.0, "farthest-point sampling": 0.0}
        kept = []
        for _ in range(repeats):
            env.sim.step(env.action_space.sample())
            t0 = time.perf_counter()
            depth = cam.render_depth(data)
            t1 = time.perf_counter()
            pose = data.cam_xpos[cam.cam_id], data.cam_xmat[cam.cam_id]
            pts, _ = depth_to_world_points(depth, cam.fovy, *pose, far=cam.far, rays=cam._rays)
            pts = pts[crop_mask(pts, cam.crop_low, cam.crop_high)]
            t2 = time.perf_counter()
            farthest_point_sample(pts, cfg.n_points)
            t3 = time.perf_counter()
            times["depth render"] += t1 - t0
            times["back-project + crop"] += t2 - t1
            times["farthest-point sampling"] += t3 - t2
            kept.append(len(pts))
        out = {k: 1e3 * v / repeats for k, v in times.items()}
        out["points after crop (median)"] = float(np.median(kept))
        return out
    finally:
        env.close()


def encoder_ms(batch: int, n_points: int, repeats: int, backward: bool) -> float:
    import torch

    try:
        from lerobot_sodp.nets.point_encoder import PointCloudEncoder
    except ImportError:
        from lerobot_sodp.nets.encoders import PointCloudEncoder

    enc = PointCloudEncoder(in_dim=3, dims=(64, 128, 256), out_dim=64)
    x = torch.randn(batch, n_points, 3)
    for _ in range(3):
        enc(x).sum().backward() if backward else enc(x)
    start = time.perf_counter()
    for _ in range(repeats):
        if backward:
            enc.zero_grad()
            enc(x).sum().backward()
        else:
            with torch.no_grad():
                enc(x)
    return 1e3 * (time.perf_counter() - start) / repeats


def main() -> None:
    formatter = argparse.RawDescriptionHelpFormatter
    parser = argparse.ArgumentParser(
        prog="python -m eval.bench_pointcloud", description=__doc__, formatter_class=formatter
    )
    parser.add_argument("--tasks", default="door,hammer,pen")
    parser.add_argument("--steps", type=int, default=600, help="timed env steps per task and mode")
    parser.add_argument("--size", type=int, default=84, help="depth image width = height")
    parser.add_argument("--n_points", type=int, default=512)
    parser.add_argument("--cores", type=int, default=1, help="CPU cores to pin the process to")
    parser.add_argument("--batches", default="1,64,256", help="encoder batch sizes (clouds per forward)")
    args = parser.parse_args()

    if args.cores == 1:
        os.environ.setdefault("LP_NUM_THREADS", "0")
    import torch

    os.sched_setaffinity(0, set(sorted(os.sched_getaffinity(0))[: args.cores]))
    torch.set_num_threads(args.cores)
    cpu = platform.processor() or platform.machine()
    print(f"# Point-cloud benchmark: {cpu}, pinned to {args.cores} core(s)")
    print(f"# depth {args.size}x{args.size}, {args.n_points} points, torch {torch.__version__}")
    print()
    print("| task | point-cloud env steps/s | env steps/s without rendering | point cloud cost (ms/step) |")
    print("|---|---|---|---|")
    stages = {}
    for task in args.tasks.split(","):
        with_pc = env_steps_per_second(task, args.steps, True, args)
        without = env_steps_per_second(task, args.steps, False, args)
        print(f"| {task} | {with_pc:.0f} | {without:.0f} | {1e3 / with_pc - 1e3 / without:.2f} |")
        stages[task] = stage_times_ms(task, args)
    print()
    names = list(next(iter(stages.values())))
    print("| stage (ms per frame) | " + " | ".join(stages) + " |")
    print("|---|" + "---|" * len(stages))
    for name in names:
        print(f"| {name} | " + " | ".join(f"{stages[t][name]:.2f}" for t in stages) + " |")
    print()
    encoder = f"PointCloudEncoder(3, (64,128,256), 64), (B, {args.n_points}, 3)"
    print(f"| {encoder} | forward ms | forward+backward ms |")
    print("|---|---|---|")
    for batch in (int(b) for b in args.batches.split(",")):
        fwd = encoder_ms(batch, args.n_points, repeats=20, backward=False)
        both = encoder_ms(batch, args.n_points, repeats=10, backward=True)
        print(f"| B = {batch} | {fwd:.2f} | {both:.2f} |")


if __name__ == "__main__":
    main()
