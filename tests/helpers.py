"""Small real LeRobotDatasets for tests, written through LeRobot's own add_frame/save_episode path."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from lerobot_sodp.configuration_sodp import SODPConfig
    from lerobot_sodp.finetune.config import FinetunePipelineConfig

REPO_ROOT = Path(__file__).resolve().parents[1]
# The env timeout of tests whose workers crash: a dead worker is seen at once (its pipe closes), so the bound
# only ends a hung one, and it also covers the workers' start-up (imports) on a loaded machine.
HUNG_WORKER_S = 900.0
VENV_BIN = Path(sys.executable).parent


def make_state_dataset(
    root: Path,
    n_episodes: int = 3,
    length: int = 40,
    obs_dim: int = 39,
    act_dim: int = 4,
    act_shape: tuple[int, ...] | None = None,
    seed: int = 0,
    repo_id: str = "local/test",
    obs_key: str = "observation.state",
    tasks: tuple[str, ...] = ("reach-v3",),
) -> Path:
    """Episodes whose action is a fixed linear function of the state, so a planner can learn it."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    rng = np.random.default_rng(seed)
    features = {
        obs_key: {"dtype": "float32", "shape": (obs_dim,), "names": None},
        "action": {"dtype": "float32", "shape": act_shape or (act_dim,), "names": None},
    }
    ds = LeRobotDataset.create(repo_id=repo_id, fps=80, features=features, root=root, use_videos=False)
    weights = rng.normal(size=(obs_dim, act_dim)).astype(np.float32) / np.sqrt(obs_dim)
    for ep in range(n_episodes):
        state = rng.normal(size=(length, obs_dim)).astype(np.float32)
        actions = np.tanh(state @ weights).astype(np.float32)
        if act_shape is not None:
            actions = np.resize(actions, (length, *act_shape)).astype(np.float32)
        for t in range(length):
            ds.add_frame({obs_key: state[t], "action": actions[t], "task": tasks[ep % len(tasks)]})
        ds.save_episode()
    ds.finalize()
    return root


def sodp_train_args(
    repo_id: str, root: Path, out: Path, steps: int = 30, batch_size: int = 8, extra: tuple[str, ...] = ()
) -> list[str]:
    """A short offline `lerobot-train --policy.type=sodp` command line on the CPU."""
    return [
        "lerobot-train",
        "--policy.type=sodp",
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={root}",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        *extra,
        f"--steps={steps}",
        f"--batch_size={batch_size}",
        "--num_workers=0",
        "--env_eval_freq=0",
        f"--output_dir={out}",
    ]


def run_cli(args: list[str], timeout: int = 600, env: dict | None = None) -> subprocess.CompletedProcess:
    """Run one of the venv's console scripts offline; fail with its output if it exits non-zero."""
    return _run([str(VENV_BIN / args[0]), *args[1:]], timeout, env)


def run_module(module: str, args: list[str], timeout: int = 600, env: dict | None = None):
    """`python -m module args` as `run_cli` runs a script: for commands not yet installed in the venv."""
    return _run([sys.executable, "-m", module, *args], timeout, env)


def _run(cmd: list[str], timeout: int, env: dict | None) -> subprocess.CompletedProcess:
    full_env = {
        **os.environ,
        "HF_HUB_OFFLINE": "1",
        "MUJOCO_GL": "egl",
        "WANDB_MODE": "disabled",
        **(env or {}),
    }
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=full_env, cwd=REPO_ROOT)


def free_port() -> int:
    """A TCP port nothing listens on now (the OS picks it), for a launcher's rendezvous."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def fabricate_step_outputs(plan, rng, no_op: tuple[str, ...] = ()) -> dict[str, float]:
    """Write, for every step of `plan`, the files its CLI writes (done.json, eval_info.json, metrics.csv, the
    SAC buffer), with made-up numbers; return eval step name -> success written. Fine-tune runs named in
    `no_op` never applied their regulariser."""
    import json

    from eval.reproduce_lib.steps import step_dir
    from lerobot_sodp.finetune.metrics import MetricsLog, per_task_metric_columns

    written = {}
    for s in plan.steps.values():
        folder = step_dir(plan.work, s.name)
        (folder / "out").mkdir(parents=True)
        kind = s.meta["kind"]
        if kind == "sac":
            n = s.meta["steps"]
            dones = np.zeros(n, np.float32)
            dones[499::500] = 1
            success = (rng.random(n) < 0.002).astype(np.float32)
            np.savez(
                folder / "out" / f"{s.meta['task']}.npz",
                observations=np.zeros((n, 39), np.float32),
                actions=np.zeros((n, 4), np.float32),
                rewards=np.zeros(n, np.float32),
                dones=dones,
                success=success,
            )
            if f"out/{s.meta['task']}_curve.json" in s.keep:  # a learning curve every n/4 env steps
                points = [{"env_steps": n * k // 4, "success_rate": float(rng.integers(0, 21)) / 20}
                          for k in range(1, 5)]  # fmt: skip
                (folder / "out" / f"{s.meta['task']}_curve.json").write_text(json.dumps({"points": points}))
        elif kind == "eval":
            groups = {t: {"pc_success": float(rng.integers(0, 101))} for t in s.meta["tasks"]}
            (folder / "out" / "eval_info.json").write_text(json.dumps({"per_group": groups}))
            written[s.name] = groups
        elif kind == "finetune_multi":
            tasks = list(s.meta["tasks"])
            columns = per_task_metric_columns(tasks)  # none for one task
            log = MetricsLog(folder / "out" / "metrics.csv", extra_columns=columns)
            for it in range(1, 4):
                per_task = {f"eval_success_rate/{t}": it / 4 for t in tasks if columns}
                log.append({"iteration": it, "phase": "train", "env_steps": 1000 * it * len(tasks),
                            "seed_env_steps": 2000, "eval_success_rate": 0.5, "reg_updates": 4,
                            **per_task})  # fmt: skip
        elif kind == "finetune":
            log = MetricsLog(folder / "out" / "metrics.csv")
            reg_updates = 0 if s.name in no_op else 4
            for it in range(1, 4):
                log.append({"iteration": it, "phase": "train", "env_steps": 1000 * it, "seed_env_steps": 500,
                            "eval_success_rate": it / 4, "reg_updates": reg_updates})  # fmt: skip
        (folder / "done.json").write_text(json.dumps({"name": s.name, "cmd": s.cmd, "wall_s": 60.0}))
    return written


# ---- A pre-trained planner and fine-tune configs on the toy target env


def build_pretrained_checkpoint(base: Path) -> Path:
    """A 30-step lerobot-train SODP checkpoint (39-d state, 4-d action), built once per test session."""
    ckpt = base / "pretrain" / "checkpoints" / "last" / "pretrained_model"
    if not ckpt.exists():
        data = base / "pretrain_data"
        if not data.exists():
            make_state_dataset(data, repo_id="local/ft")
        out = run_cli(sodp_train_args("local/ft", data, base / "pretrain"))
        assert out.returncode == 0, out.stderr[-3000:]
    return ckpt


def make_cfg(
    ckpt: Path, out: Path, resume: bool = False, env_kwargs: dict | None = None, **ft
) -> FinetunePipelineConfig:
    """A toy-target fine-tune of `ckpt` into `out`: small, sync envs, one thread; `ft` overrides fields."""
    from lerobot.configs.policies import PreTrainedConfig

    from lerobot_sodp.envs.toy_target import ToyTargetEnvConfig
    from lerobot_sodp.finetune.config import FinetuneConfig, FinetunePipelineConfig

    policy = PreTrainedConfig.from_pretrained(ckpt, cli_overrides=["--device=cpu"])
    policy.pretrained_path = ckpt
    defaults = dict(
        n_envs=4,
        async_envs=False,
        total_env_steps=10_000,
        n_init_episodes=0,
        minibatch_size=16,
        update_epochs=2,
        eval_freq=-1,
        save_freq=0,
        lr=1e-4,
        torch_threads=1,
        critic_warmup_iterations=0,
        ddim_steps=None,  # the toy planner's own 10 steps (its tests' outcomes are tuned to them)
        clip_eps_base=None,  # one clip range and no KL stop: the toy tests' steps are large on purpose
        target_kl=None,
        precision="fp32",  # "auto" is bf16 on some CPUs: the tests' thresholds are for one precision
    )
    env = ToyTargetEnvConfig(**{"episode_length": 8, **(env_kwargs or {})})
    return FinetunePipelineConfig(
        env=env,
        policy=policy,
        finetune=FinetuneConfig(**{**defaults, **ft}),
        output_dir=out,
        seed=7,
        resume=resume,
    )


def assert_same_rows(rows: list[dict], rows_b: list[dict]) -> None:
    """Two runs' metrics.csv rows agree in every filled column but the timing one (a resumed run against an
    uninterrupted one)."""
    import pytest

    def comparable(row: dict) -> dict:
        return {k: v for k, v in row.items() if k != "env_steps_per_s" and v != ""}

    assert len(rows) == len(rows_b)
    for a, b in zip(rows, rows_b):
        a, b = comparable(a), comparable(b)
        assert a.keys() == b.keys(), (a["iteration"], a.keys() ^ b.keys())
        for k in a:
            if k == "phase":
                assert a[k] == b[k]
            else:
                assert float(b[k]) == pytest.approx(float(a[k]), rel=1e-4, abs=1e-6), (a["iteration"], k)


# ---- SODP policy configs


def make_config(**overrides) -> SODPConfig:
    """A fresh SODP config on Meta-World's shapes (39-d state, 4-d action; `with_pointcloud` adds points)."""
    from lerobot.configs import FeatureType, PolicyFeature

    from lerobot_sodp.configuration_sodp import SODPConfig
    from lerobot_sodp.constants import ACTION, OBS_POINTCLOUD, OBS_STATE

    feats = {OBS_STATE: PolicyFeature(type=FeatureType.STATE, shape=(39,))}
    if overrides.pop("with_pointcloud", False):
        feats[OBS_POINTCLOUD] = PolicyFeature(type=FeatureType.STATE, shape=(64, 3))
    return SODPConfig(
        device="cpu",
        input_features=feats,
        output_features={ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(4,))},
        **overrides,
    )


# ---- DP3 zarr stores


LENGTHS = (5, 3, 4)


def make_store(path: Path, zarr_format: int, *, n_points=16, channels=6, state_dim=24, action_dim=26, seed=0):
    """A DP3-layout store: data/{point_cloud,state,action,img}, meta/episode_ends (cumulative)."""
    rng = np.random.default_rng(seed)
    total = sum(LENGTHS)
    arrays = {
        "data/point_cloud": rng.normal(size=(total, n_points, channels)).astype(np.float32),
        "data/state": rng.normal(size=(total, state_dim)).astype(np.float32),
        "data/action": rng.uniform(-1, 1, size=(total, action_dim)).astype(np.float32),
        "data/img": rng.integers(0, 255, size=(total, 8, 8, 3)).astype(
            np.uint8
        ),  # present in DP3, not converted
        "meta/episode_ends": np.cumsum(LENGTHS).astype(np.int64),
    }
    write_store(path, zarr_format, arrays)
    return arrays


def write_store(path: Path, zarr_format: int, arrays: dict[str, np.ndarray]) -> None:
    import zarr

    root = zarr.open_group(str(path), mode="w", zarr_format=zarr_format)
    for key, value in arrays.items():
        group, name = key.split("/")
        # several chunks per array, as DP3 writes them (zarr needs sizes >= 1, also for empty arrays)
        chunks = tuple(max(1, d) for d in (min(4, len(value)), *value.shape[1:]))
        if zarr_format == 2:
            from numcodecs import Blosc  # DP3's compressor

            compressor = Blosc(cname="zstd", clevel=3, shuffle=Blosc.BITSHUFFLE)
            root.require_group(group).create_array(name, data=value, chunks=chunks, compressors=compressor)
        else:
            root.require_group(group).create_array(name, data=value, chunks=chunks)
