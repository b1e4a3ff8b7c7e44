"""lerobot-sodp-collect: SAC buffers that the converter reads, and datasets recorded by behaviours."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_sodp.envs.metaworld_config import MetaworldStateEnvConfig
from lerobot_sodp.scripts import collect as collect_script

BIN = Path(sys.executable).parent


def run(tool: str, *args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    res = subprocess.run(
        [str(BIN / tool), "--progress=false", *args],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, **(env or {})},
    )
    assert res.returncode == 0, res.stderr[-3000:]
    return res


def test_sac_buffer_to_dataset_with_first_half(tmp_path):
    out = tmp_path / "sac"
    scratch = tmp_path / "tmpdir"
    scratch.mkdir()
    run(
        "lerobot-sodp-collect",
        "--behavior=sac",
        "--sac.steps=2000",
        "--env.task=reach-v3",
        f"--output_dir={out}",
        "--sac.learning_starts=200",
        "--sac.batch_size=64",
        "--sac.net_arch=[64,64]",
        "--sac.save_sb3_buffer=true",
        env={"TMPDIR": str(scratch)},
    )
    assert list(scratch.iterdir()) == []  # no SB3-<date> log folder left in the temp dir
    assert sorted(p.name for p in out.iterdir()) == [
        "reach-v3.npz",
        "reach-v3_replay_buffer.pkl",
        "reach-v3_sac.json",
        "reach-v3_sac.zip",
    ]
    buf = dict(np.load(out / "reach-v3.npz"))
    assert buf["observations"].shape == (2000, 39) and buf["actions"].shape == (2000, 4)
    assert buf["dones"].sum() >= 4 and buf["dones"][-1] == 1  # 500-step truncations (or earlier successes)
    # The recorded stream is SAC's own replay buffer, transition for transition.
    from stable_baselines3.common.save_util import load_from_pkl

    sb3 = load_from_pkl(out / "reach-v3_replay_buffer.pkl")
    np.testing.assert_array_equal(sb3.observations[:, 0], buf["observations"])
    np.testing.assert_array_equal(sb3.actions[:, 0], buf["actions"])
    np.testing.assert_array_equal(sb3.rewards[:, 0], buf["rewards"])
    np.testing.assert_array_equal(sb3.dones[:, 0], buf["dones"])

    root = tmp_path / "ds"
    run(
        "lerobot-sodp-convert",
        "--format=flat",
        f"--input={out}",
        "--select=first:0.5",
        "--repo_id=local/sac",
        f"--root={root}",
    )
    ds = LeRobotDataset("local/sac", root=root)
    ends = np.flatnonzero(buf["dones"]) + 1
    lengths = np.diff(np.concatenate(([0], ends)))
    n_keep = max(1, int(np.searchsorted(np.cumsum(lengths), 1000, side="right")))
    assert ds.num_episodes == n_keep and ds.num_frames == int(np.cumsum(lengths)[n_keep - 1])
    got = np.stack([ds[i]["observation.state"].numpy() for i in range(ds.num_frames)])
    np.testing.assert_array_equal(got, buf["observations"][: ds.num_frames])
    assert list(ds.meta.tasks.index) == ["reach-v3"]
    assert ds.features["next.success"]["shape"] == (1,)


def test_scripted_multi_task_dataset_replays_exactly(tmp_path):
    root = tmp_path / "scripted"
    run(
        "lerobot-sodp-collect",
        "--behavior=scripted",
        "--env.type=metaworld_state",
        "--env.task=reach-v3,drawer-close-v3",
        "--env.episode_length=60",
        "--n_episodes=2",
        "--noise=0.5",
        "--random_action_prob=0.2",
        "--seed=3",
        "--repo_id=local/scripted",
        f"--root={root}",
    )
    ds = LeRobotDataset("local/scripted", root=root)
    assert ds.num_episodes == 4 and list(ds.meta.tasks.index) == ["reach-v3", "drawer-close-v3"]
    assert ds.features["observation.state"]["shape"] == (39,) and ds.features["action"]["shape"] == (4,)
    assert {"next.reward", "next.done", "next.success"} <= set(ds.features)
    # Replaying the recorded actions from the recorded seed reproduces the recorded observations and rewards:
    # frames, actions and rewards are aligned exactly as the env produced them.
    env_cfg = MetaworldStateEnvConfig(task="reach-v3,drawer-close-v3", episode_length=60)
    # episode j of task i resets with seed + i * n_episodes + j
    for ep, (task, seed) in enumerate([("reach-v3", 3), ("reach-v3", 4), ("drawer-close-v3", 5)]):
        a, b = ds.meta.episodes[ep]["dataset_from_index"], ds.meta.episodes[ep]["dataset_to_index"]
        frames = [ds[i] for i in range(a, b)]
        assert frames[0]["task"] == task
        env = env_cfg.make_single_env(task)
        obs, _ = env.reset(seed=seed)
        for t, fr in enumerate(frames):
            np.testing.assert_allclose(fr["observation.state"].numpy(), obs["agent_pos"], rtol=0, atol=1e-6)
            obs, reward, terminated, truncated, info = env.step(fr["action"].numpy())
            assert abs(fr["next.reward"].item() - reward) < 1e-4
            assert fr["next.done"].item() == (terminated or truncated) == (t == len(frames) - 1)
            assert fr["next.success"].item() == info["is_success"]
        env.close()


def test_random_behavior_in_process(tmp_path, monkeypatch):
    root = tmp_path / "random"
    argv = [
        "lerobot-sodp-collect",
        "--progress=false",
        "--behavior=random",
        "--env.type=metaworld_state",
        "--env.task=push-v3",
        "--env.episode_length=30",
        "--n_episodes=2",
        f"--root={root}",
    ]
    monkeypatch.setattr(sys, "argv", argv)
    collect_script.main()
    ds = LeRobotDataset("x", root=root)
    assert [ds.meta.episodes[i]["length"] for i in range(2)] == [30, 30]
    actions = np.stack([ds[i]["action"].numpy() for i in range(len(ds))])
    assert np.abs(actions).max() <= 1.0 and actions.std() > 0.3
    # A second run onto the same root refuses and leaves it as it was.
    before = sorted(p.relative_to(root) for p in root.rglob("*"))
    monkeypatch.setattr(sys, "argv", argv)
    try:
        collect_script.main()
        raise AssertionError("expected SystemExit")
    except SystemExit as exc:
        assert "already exists" in str(exc.code)
    assert sorted(p.relative_to(root) for p in root.rglob("*")) == before


def test_help_documents_every_field():
    import dataclasses

    res = subprocess.run(
        [str(BIN / "lerobot-sodp-collect"), "--help"], capture_output=True, text=True, timeout=120
    )
    assert res.returncode == 0
    for f in dataclasses.fields(collect_script.CollectConfig):
        assert f"--{f.name}" in res.stdout, f.name
    assert "--sac.steps" in res.stdout and "--env.type" in res.stdout
