"""How eval's scripts run the project: its console scripts offline, their work folders, the generated data
and the small planner that the benchmarks and the kill test fine-tune, and a fine-tuner built in process.

The scripts measure the commands a user runs, so they launch the venv's own console scripts (`BIN`) rather
than import their internals, with the Hub, W&B and the display out of the way (`offline_env`).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]
# The venv's console scripts (lerobot-train, lerobot-sodp-*), beside the interpreter running eval.
BIN = Path(sys.executable).parent
# The flat buffers' shapes here: Meta-World's state and action (and the toy planner's).
OBS_DIM, ACT_DIM = 39, 4


def offline_env(**extra: str) -> dict[str, str]:
    """This process's environment for a subprocess, offline (no Hub, no W&B) and rendering headless, plus
    `extra`."""
    return {
        **os.environ,
        "HF_HUB_OFFLINE": "1",
        "HF_DATASETS_OFFLINE": "1",
        "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
        "WANDB_MODE": "disabled",
        **extra,
    }


def run(cmd: list[str], log: Path, timeout: float = 1800, env: dict[str, str] | None = None) -> None:
    """Run `cmd` with its output appended to `log`; exit with the log's path if it fails."""
    with open(log, "a") as f:
        res = subprocess.run(
            cmd, stdout=f, stderr=subprocess.STDOUT, env=env or offline_env(), timeout=timeout
        )
    if res.returncode != 0:
        raise SystemExit(f"{cmd[0]} failed (exit {res.returncode}); see {log}")


@contextlib.contextmanager
def work_folder(kept: Path | None, prefix: str) -> Iterator[Path]:
    """`kept` (created if missing, left in place), or a temporary folder removed when the body succeeds: a
    failed run keeps its folder, whose logs say why."""
    work = kept or Path(tempfile.mkdtemp(prefix=prefix))
    work.mkdir(parents=True, exist_ok=True)
    yield work
    if kept is None:
        shutil.rmtree(work, ignore_errors=True)


def write_flat_buffer(
    path: Path,
    rng: np.random.Generator,
    transitions: int,
    length: int,
    *,
    success_share: float | None = 0.1,
    actions: Callable[[np.random.Generator, tuple[int, int]], np.ndarray] | None = None,
) -> int:
    """A flat replay buffer as SAC's collector writes one (`<task>.npz`: observations, actions, rewards, dones
    and, unless `success_share` is None, success), `length`-step episodes of random values; returns the
    transitions written. `actions(rng, shape)` draws the actions (default: uniform in [-1, 1])."""
    dones = np.zeros(transitions, np.float32)
    dones[length - 1 :: length] = 1
    shape = (transitions, ACT_DIM)
    arrays = {
        "observations": rng.normal(size=(transitions, OBS_DIM)).astype(np.float32),
        "actions": (actions(rng, shape) if actions else rng.uniform(-1, 1, shape)).astype(np.float32),
        "rewards": rng.normal(size=transitions).astype(np.float32),
        "dones": dones,
    }
    if success_share is not None:
        arrays["success"] = (rng.random(transitions) < success_share).astype(np.float32)
    np.savez(path, **arrays)
    return transitions


def build_planner(work: Path, steps: int = 200) -> Path:
    """Flat buffers -> lerobot-sodp-convert -> `steps` lerobot-train steps: a 39-d state, 4-d action planner
    (its checkpoint; one already under `work` is reused). What it does depends little on its weights, so
    the compute benchmarks and the kill test fine-tune it instead of a real planner."""
    ckpt = work / "pretrain" / "checkpoints" / "last" / "pretrained_model"
    if ckpt.exists():
        return ckpt
    buffers = work / "buffers"
    buffers.mkdir(parents=True, exist_ok=True)
    near_half = lambda rng, shape: np.clip(0.5 + 0.1 * rng.normal(size=shape), -1, 1)  # noqa: E731
    write_flat_buffer(
        buffers / "toy.npz", np.random.default_rng(0), 20 * 50, 50, success_share=None, actions=near_half
    )
    data = work / "data"
    log = work / "pretrain.log"
    run(
        [
            str(BIN / "lerobot-sodp-convert"),
            "--format=flat",
            f"--input={buffers}",
            "--repo_id=local/kill",
            f"--root={data}",
            "--progress=false",
            "--overwrite=true",
        ],
        log,
    )
    shutil.rmtree(work / "pretrain", ignore_errors=True)
    run(
        [
            str(BIN / "lerobot-train"),
            "--policy.type=sodp",
            "--dataset.repo_id=local/kill",
            f"--dataset.root={data}",
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
            f"--steps={steps}",
            "--batch_size=32",
            f"--save_freq={steps}",
            f"--log_freq={max(steps // 2, 1)}",
            "--env_eval_freq=0",
            "--num_workers=0",
            "--wandb.enable=false",
            f"--output_dir={work / 'pretrain'}",
        ],
        log,
    )
    return ckpt


def make_finetuner(policy_path: str | Path, task: str, output_dir: Path, *, device: str = "cpu",
                   seed: int | None = None, split_state: bool = False, **finetune):  # fmt: skip
    """The fine-tuner `lerobot-sodp-finetune` runs, built in this process on Meta-World `task` from the
    checkpoint at `policy_path`, with `finetune` as its FinetuneConfig fields (the rest its defaults): the
    benchmarks time and probe its parts directly. `split_state`: the env's `--env.split_state` (the
    observations of a LeRobot DiffusionPolicy)."""
    from lerobot.configs.policies import PreTrainedConfig

    import lerobot_sodp  # noqa: F401 (registers the sodp policy type)
    from lerobot_sodp.envs.metaworld_config import MetaworldStateEnvConfig
    from lerobot_sodp.finetune.config import FinetuneConfig, FinetunePipelineConfig
    from lerobot_sodp.scripts.finetune import start_run

    policy = PreTrainedConfig.from_pretrained(policy_path, cli_overrides=[f"--device={device}"])
    policy.pretrained_path = Path(policy_path)
    cfg = FinetunePipelineConfig(
        env=MetaworldStateEnvConfig(task=task, split_state=split_state),
        policy=policy,
        finetune=FinetuneConfig(**finetune),
        output_dir=output_dir,
        **({} if seed is None else {"seed": seed}),
    )
    return start_run(cfg)
