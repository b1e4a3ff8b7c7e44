"""`make demo`: the whole SODP pre-training loop on CPU, end to end, with LeRobot's own CLIs.

1. Collect a small sub-optimal multi-task dataset: Meta-World's scripted expert policies with Gaussian action
   noise and a share of uniformly random actions (an honest, documented behaviour source; see README "Demo").
2. Pre-train one task-agnostic SODP planner on all tasks with `lerobot-sodp-train` (LeRobot's `lerobot-train`
   with the in-memory data path; no task id, no reward).
3. Evaluate it on every task with `lerobot-eval --env.type=metaworld_state`.
4. Print a per-task table: success of the behaviour data beside the success of the planner.

Each run writes to a fresh folder under --output_root, so nothing earlier is overwritten.
"""

import json
import logging
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import draccus
import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_TASKS = "reach-v3,push-v3,drawer-close-v3,button-press-topdown-v3"


@dataclass
class DemoConfig:
    # Meta-World v3 tasks of the multi-task dataset (one planner for all of them).
    tasks: str = DEFAULT_TASKS
    # Scripted episodes per task.
    n_episodes: int = 25
    # Std of the Gaussian noise added to the scripted expert's action (actions live in [-1, 1]).
    noise: float = 0.5
    # Probability that a step's action is replaced by a uniformly random one.
    random_action_prob: float = 0.3
    # lerobot-sodp-train steps and batch size for pre-training.
    steps: int = 4000
    batch_size: int = 64
    # lerobot-eval episodes per task (run as one vectorised batch per task).
    eval_episodes: int = 10
    # Training preset passed to lerobot-sodp-train --config_path.
    preset: Path = REPO_ROOT / "policies" / "sodp_metaworld_state.json"
    # Each run gets its own timestamped folder here.
    output_root: Path = REPO_ROOT / "outputs" / "demo"
    seed: int = 0


def run_step(title: str, args: list[str], log: Path) -> None:
    """Run one CLI with its own progress bar on the terminal; its full log goes to `log`."""
    print(f"\n=== {title}\n    $ {' '.join(args)}\n    (log: {log})", flush=True)
    # One intra-op thread: the CPU-sized planner gains nothing from more, and oversubscribed OpenMP threads
    # slow training by an order of magnitude when the other core is busy (data-loading workers, envs).
    env = {
        **os.environ,
        "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
        "WANDB_MODE": "disabled",
        "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1"),
    }
    exe = Path(sys.executable).parent / args[0]
    with open(log, "w") as fh:
        proc = subprocess.Popen(
            [str(exe), *args[1:]], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env
        )
        assert proc.stdout is not None
        for raw in iter(lambda: proc.stdout.read1(4096), b""):
            text = raw.decode(errors="replace")
            fh.write(text)
            # Echo progress bars (carriage-return updates), not LeRobot's INFO stream.
            for chunk in text.replace("\r", "\n\r").split("\n"):
                if chunk.startswith("\r") and "%" in chunk:
                    sys.stderr.write(chunk[:150])
                    sys.stderr.flush()
        code = proc.wait()
    sys.stderr.write("\n")
    if code != 0:
        tail = log.read_text().splitlines()[-30:]
        raise SystemExit(f"{args[0]} failed (exit {code}); last lines of {log}:\n" + "\n".join(tail))


def data_success_by_task(root: Path) -> dict[str, tuple[int, float]]:
    """Per task: (episodes, share of episodes that reach success at some step) in the collected data."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("local/sodp_demo", root=root)
    table = ds.hf_dataset.with_format("numpy")
    episodes = np.asarray(table["episode_index"])
    success = np.asarray(table["next.success"]).reshape(-1)
    task_idx = np.asarray(table["task_index"])
    names = {int(i): t for t, i in zip(ds.meta.tasks.index, ds.meta.tasks["task_index"])}
    out: dict[str, tuple[int, float]] = {}
    for t_id, name in names.items():
        eps = np.unique(episodes[task_idx == t_id])
        wins = [success[episodes == e].any() for e in eps]
        out[name] = (len(eps), float(np.mean(wins)) if wins else 0.0)
    return out


def print_table(data: dict[str, tuple[int, float]], eval_info: dict, tasks: list[str]) -> None:
    groups = eval_info["per_group"]
    print(
        "\nSODP demo: one task-agnostic planner pre-trained on noisy scripted data (no task id, no reward)\n"
    )
    print(
        f"{'task':28s} {'data episodes':>13s} {'data success':>13s} "
        f"{'planner success':>16s} {'eval episodes':>14s}"
    )
    for task in tasks:
        n_ep, share = data.get(task, (0, float("nan")))
        g = groups.get(task, {})
        print(
            f"{task:28s} {n_ep:13d} {share * 100:12.0f}% {g.get('pc_success', float('nan')):15.0f}% "
            f"{g.get('n_episodes', 0):14d}"
        )
    overall = eval_info.get("overall", {})
    print(f"{'overall':28s} {'':13s} {'':13s} {overall.get('pc_success', float('nan')):15.1f}%")


@draccus.wrap()
def main(cfg: DemoConfig) -> None:
    logging.basicConfig(level=logging.WARNING)
    from lerobot_sodp.envs.metaworld_config import resolve_metaworld_tasks

    tasks = resolve_metaworld_tasks(cfg.tasks)
    run_dir = cfg.output_root / time.strftime("%Y%m%d-%H%M%S")
    run_dir.mkdir(parents=True, exist_ok=False)
    data_root, train_dir, eval_dir = run_dir / "data", run_dir / "train", run_dir / "eval"
    start = time.time()
    print(f"SODP demo -> {run_dir}\ntasks: {', '.join(tasks)}")

    run_step(
        "1/3 collect noisy scripted data (lerobot-sodp-collect)",
        [
            "lerobot-sodp-collect",
            "--behavior=scripted",
            "--env.type=metaworld_state",
            f"--env.task={','.join(tasks)}",
            f"--n_episodes={cfg.n_episodes}",
            f"--noise={cfg.noise}",
            f"--random_action_prob={cfg.random_action_prob}",
            f"--seed={cfg.seed}",
            "--repo_id=local/sodp_demo",
            f"--root={data_root}",
        ],
        run_dir / "collect.log",
    )
    run_step(
        "2/3 pre-train SODP on all tasks (lerobot-sodp-train: lerobot-train with the in-memory data path)",
        [
            "lerobot-sodp-train",
            f"--config_path={cfg.preset}",
            "--dataset.repo_id=local/sodp_demo",
            f"--dataset.root={data_root}",
            "--policy.device=cpu",
            f"--steps={cfg.steps}",
            f"--batch_size={cfg.batch_size}",
            "--num_workers=2",
            f"--save_freq={cfg.steps}",
            f"--log_freq={max(cfg.steps // 10, 1)}",
            f"--seed={cfg.seed}",
            f"--output_dir={train_dir}",
        ],
        run_dir / "train.log",
    )
    run_step(
        "3/3 evaluate on every task (lerobot-eval)",
        [
            "lerobot-eval",
            f"--policy.path={train_dir / 'checkpoints' / 'last' / 'pretrained_model'}",
            "--env.type=metaworld_state",
            f"--env.task={','.join(tasks)}",
            "--env.render_size=128",
            "--env.video_episodes=1",  # one video per task; rendering every episode was half the demo's time
            "--eval.use_async_envs=false",  # one process: on 2 cores worker processes only add overhead
            f"--eval.n_episodes={cfg.eval_episodes}",
            f"--eval.batch_size={cfg.eval_episodes}",
            "--policy.device=cpu",
            f"--seed={cfg.seed + 10_000}",
            f"--output_dir={eval_dir}",
        ],
        run_dir / "eval.log",
    )
    eval_info = json.loads((eval_dir / "eval_info.json").read_text())
    print_table(data_success_by_task(data_root), eval_info, tasks)
    print(f"\ndone in {(time.time() - start) / 60:.1f} min; videos in {eval_dir / 'videos'}")


if __name__ == "__main__":
    main()
