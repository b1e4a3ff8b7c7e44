"""The fast writer must produce what LeRobot's add_frame/save_episode path produces, only faster."""

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_sodp.data.writing.writer import PROVENANCE_PATH, Episode, write_dataset

FEATURES = {
    "observation.state": {"dtype": "float32", "shape": (39,), "names": None},
    "observation.pointcloud": {"dtype": "float32", "shape": (32, 3), "names": None},
    "action": {"dtype": "float32", "shape": (4,), "names": None},
    "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
    "next.done": {"dtype": "bool", "shape": (1,), "names": None},
}


def _episodes(seed: int = 0) -> list[Episode]:
    rng = np.random.default_rng(seed)
    out = []
    for length, task in [(21, "reach-v3"), (13, "push-v3"), (34, "reach-v3")]:
        frames = {
            "observation.state": rng.normal(size=(length, 39)).astype(np.float32),
            "observation.pointcloud": rng.normal(size=(length, 32, 3)).astype(np.float32),
            "action": rng.uniform(-1, 1, size=(length, 4)).astype(np.float32),
            "next.reward": rng.normal(size=length).astype(np.float32),
            "next.done": np.arange(length) == length - 1,
        }
        out.append(Episode(frames=frames, task=task))
    return out


def _write_with_add_frame(episodes: list[Episode], root: Path) -> LeRobotDataset:
    ds = LeRobotDataset.create("test/slow", fps=80, features=FEATURES, root=root, use_videos=False)
    for ep in episodes:
        for t in range(len(ep.frames["action"])):
            frame = {k: (v[t : t + 1] if v.ndim == 1 else v[t]) for k, v in ep.frames.items()}
            ds.add_frame({**frame, "task": ep.task})
        ds.save_episode()
    ds.finalize()
    return LeRobotDataset("test/slow", root=root)


def test_fast_writer_reads_back_like_add_frame(tmp_path):
    episodes = _episodes()
    write_dataset(
        episodes,
        repo_id="test/fast",
        root=tmp_path / "fast",
        fps=80,
        features=FEATURES,
        provenance={"source": "unit test"},
        show_progress=False,
    )
    fast = LeRobotDataset("test/fast", root=tmp_path / "fast")
    slow = _write_with_add_frame(episodes, tmp_path / "slow")

    assert len(fast) == len(slow) == sum(len(e.frames["action"]) for e in episodes)
    for i in range(len(fast)):
        a, b = fast[i], slow[i]
        assert a.keys() == b.keys()
        for key in a:
            if key == "task":
                assert a[key] == b[key]
            else:
                assert a[key].dtype == b[key].dtype and a[key].shape == b[key].shape, key
                assert bool((a[key] == b[key]).all()), key
    # Episode metadata (lengths, index ranges, tasks, file pointers) is identical, column for column.
    assert fast.meta.episodes.column_names == slow.meta.episodes.column_names
    for col in fast.meta.episodes.column_names:
        assert fast.meta.episodes[col] == slow.meta.episodes[col], col
    assert fast.meta.tasks.equals(slow.meta.tasks)
    assert fast.meta.info.to_dict() == {**slow.meta.info.to_dict(), "video_path": None}
    assert fast.meta.stats.keys() == slow.meta.stats.keys()
    for key, stats in slow.meta.stats.items():
        for name, value in stats.items():
            np.testing.assert_allclose(
                fast.meta.stats[key][name], value, rtol=1e-6, atol=1e-7, err_msg=f"{key}/{name}"
            )
    assert fast.meta.stats["observation.pointcloud"]["mean"].shape == (3,)
    # Per-episode stats stored in meta/episodes are identical too.
    ep_fast = pq.read_table(tmp_path / "fast/meta/episodes/chunk-000/file-000.parquet")
    ep_slow = pq.read_table(tmp_path / "slow/meta/episodes/chunk-000/file-000.parquet")
    assert ep_fast.equals(ep_slow)
    # Data files: same schema (HF features included) and values.
    d_fast = pq.read_table(tmp_path / "fast/data/chunk-000/file-000.parquet")
    d_slow = pq.read_table(tmp_path / "slow/data/chunk-000/file-000.parquet")
    assert d_fast.schema.equals(d_slow.schema) and d_fast.equals(d_slow)
    assert (tmp_path / "fast" / PROVENANCE_PATH).read_text().count("unit test") == 1
    assert "unit test" in (tmp_path / "fast/README.md").read_text()


def test_refuses_existing_root_and_cleans_up_on_error(tmp_path):
    root = tmp_path / "ds"
    root.mkdir()
    (root / "keep.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="already exists"):
        write_dataset(_episodes(), repo_id="t/x", root=root, fps=80, features=FEATURES, show_progress=False)
    assert sorted(p.name for p in root.iterdir()) == ["keep.txt"]

    bad = _episodes()
    bad[1].frames["action"] = bad[1].frames["action"][:, :3]
    with pytest.raises(
        ValueError,
        match=r"episode 1 \(task 'push-v3'\): feature 'action' expected shape \(T, \*\(4,\)\), got \(13, 3\)",
    ):
        write_dataset(
            bad, repo_id="t/x", root=tmp_path / "new", fps=80, features=FEATURES, show_progress=False
        )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]  # no root, no temporary folder left

    write_dataset(
        _episodes(1), repo_id="t/x", root=root, fps=80, features=FEATURES, overwrite=True, show_progress=False
    )
    assert not (root / "keep.txt").exists()
    assert LeRobotDataset("t/x", root=root).num_episodes == 3


def test_splits_data_files_at_the_size_limit(tmp_path, monkeypatch):
    from lerobot.datasets import feature_utils

    monkeypatch.setattr(feature_utils, "DEFAULT_DATA_FILE_SIZE_IN_MB", 1)  # ~1 MB files: several data files
    rng = np.random.default_rng(0)
    feats = {"observation.state": {"dtype": "float32", "shape": (512,), "names": None}}
    eps = [
        Episode({"observation.state": rng.normal(size=(200, 512)).astype(np.float32)}, "t") for _ in range(6)
    ]
    write_dataset(eps, repo_id="t/big", root=tmp_path / "big", fps=80, features=feats, show_progress=False)
    files = sorted((tmp_path / "big/data").glob("*/*.parquet"))
    assert len(files) > 1
    ds = LeRobotDataset("t/big", root=tmp_path / "big")
    assert ds.num_frames == 1200
    np.testing.assert_array_equal(
        ds[1000]["observation.state"].numpy(), eps[5].frames["observation.state"][0]
    )


def test_fast_stats_equal_lerobot_compute_episode_stats():
    from lerobot.datasets.compute_stats import compute_episode_stats

    from lerobot_sodp.data.writing.fast_stats import episode_stats
    from lerobot_sodp.data.writing.writer import full_features

    feats = full_features({**FEATURES, "const": {"dtype": "float32", "shape": (2,), "names": None}})
    rng = np.random.default_rng(1)
    for length in (2, 3, 17, 500):
        ep = {
            "observation.state": rng.normal(size=(length, 39)).astype(np.float32),
            "observation.pointcloud": rng.normal(size=(length, 32, 3)).astype(np.float32),
            "action": rng.uniform(-1, 1, (length, 4)).astype(np.float32),
            "next.reward": rng.normal(size=length).astype(np.float32),
            "next.done": rng.random(length) < 0.3,
            "const": np.ones((length, 2), np.float32),
            "timestamp": np.arange(length) / 80,
            "frame_index": np.arange(length),
            "episode_index": np.full(length, 3),
            "index": np.arange(10, 10 + length),
            "task_index": np.zeros(length, np.int64),
        }
        ours, theirs = episode_stats(ep, feats), compute_episode_stats(ep, feats)
        assert ours.keys() == theirs.keys()
        for key, stats in theirs.items():
            assert ours[key].keys() == stats.keys()
            for name, value in stats.items():
                assert ours[key][name].shape == value.shape, (length, key, name)
                np.testing.assert_array_equal(ours[key][name], value, err_msg=f"T={length} {key}/{name}")
