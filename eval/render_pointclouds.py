"""Render a few Adroit point clouds per task to PNG, so a user can see what the policy sees.

    python -m eval.render_pointclouds                  # eval/pointclouds/{door,hammer,pen}.png
    python -m eval.render_pointclouds --tasks door --point_dim 6 --out_dir /tmp/pc

Each PNG shows the task's camera image next to the (N, 3) world-frame point clouds of a few steps of one
random-action episode (matplotlib 3-D scatter, coloured by height, or by the points' RGB with --point_dim 6).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")


def render_task(task: str, out_dir: Path, n_frames: int, point_dim: int, seed: int) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from lerobot_sodp.envs.adroit_config import AdroitEnvConfig

    cfg = AdroitEnvConfig(task=task, point_dim=point_dim, terminate_on_success=False)
    env = cfg.make_single_env(task)
    frames_at = np.linspace(0, 120, n_frames).astype(int)
    clouds, image = [], None
    try:
        obs, _ = env.reset(seed=seed)
        env.action_space.seed(seed)
        image = env.camera.render_rgb(env.sim.data)
        for step in range(frames_at[-1] + 1):
            if step in frames_at:
                clouds.append((step, obs["pointcloud"].copy()))
            obs, *_ = env.step(env.action_space.sample() * 0.5)
    finally:
        env.close()

    fig = plt.figure(figsize=(3.2 * (n_frames + 1), 3.4), dpi=64)
    ax = fig.add_subplot(1, n_frames + 1, 1)
    ax.imshow(image)
    ax.set_title(f"{task}: camera '{cfg.camera_name}' {cfg.image_width}x{cfg.image_height}", fontsize=8)
    ax.axis("off")
    for i, (step, cloud) in enumerate(clouds):
        ax = fig.add_subplot(1, n_frames + 1, i + 2, projection="3d")
        colors = cloud[:, 3:6] if point_dim == 6 else cloud[:, 2]
        ax.scatter(
            cloud[:, 0], cloud[:, 1], cloud[:, 2], c=colors, s=2, cmap=None if point_dim == 6 else "viridis"
        )
        ax.set_title(f"step {step}: {len(cloud)} points", fontsize=8)
        ax.view_init(elev=35, azim=-100)
        ax.set_xlabel("x", fontsize=7)
        ax.set_ylabel("y", fontsize=7)
        ax.set_zlabel("z", fontsize=7)
        ax.tick_params(labelsize=6)
        ax.set_box_aspect(np.ptp(cloud[:, :3], axis=0) + 1e-3)
    fig.tight_layout()
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{task}.png"
    fig.savefig(path)
    plt.close(fig)
    return path


def main() -> None:
    parser = argparse.ArgumentParser(
        prog="python -m eval.render_pointclouds",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--tasks", default="door,hammer,pen")
    parser.add_argument("--out_dir", type=Path, default=Path(__file__).parent / "pointclouds")
    parser.add_argument("--n_frames", type=int, default=3)
    parser.add_argument("--point_dim", type=int, default=3, choices=(3, 6))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    for task in args.tasks.split(","):
        print(render_task(task.strip(), args.out_dir, args.n_frames, args.point_dim, args.seed))


if __name__ == "__main__":
    main()
