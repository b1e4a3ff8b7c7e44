"""FastLeRobotDataset returns LeRobotDataset's items and batches exactly, from memory or a memory map."""

from __future__ import annotations

import pickle
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from helpers import make_state_dataset
from lerobot.configs.default import DatasetConfig
from lerobot.configs.train import TrainPipelineConfig
from lerobot.datasets import EpisodeAwareSampler, factory
from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.scripts import lerobot_train

from lerobot_sodp.configuration_sodp import SODPConfig
from lerobot_sodp.constants import (
    ACTION,
    NEXT_DONE,
    NEXT_REWARD,
    NEXT_SUCCESS,
    OBS_ENV_STATE,
    OBS_POINTCLOUD,
    OBS_STATE,
)
from lerobot_sodp.data.loading.columns import CACHE_ENV, cache_root
from lerobot_sodp.data.loading.dataset import FastLeRobotDataset, make_pretrain_dataset
from lerobot_sodp.data.loading.sampler import CHUNK, FastEpisodeAwareSampler
from lerobot_sodp.data.loading.training import fast_pretrain_data
from lerobot_sodp.data.writing.writer import Episode, write_dataset

STORAGES = ("memory", "mmap")


@pytest.fixture(autouse=True)
def _column_cache(tmp_path, monkeypatch):
    monkeypatch.setenv(CACHE_ENV, str(tmp_path / "cache"))


def _write(root: Path, features: dict, lengths: list[int], tasks: list[str], seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    episodes = []
    for i, n in enumerate(lengths):
        frames = {}
        for key, ft in features.items():
            if ft["dtype"] == "bool":
                frames[key] = rng.random(n) < 0.3
            else:
                shape = () if tuple(ft["shape"]) == (1,) else tuple(ft["shape"])
                frames[key] = rng.normal(size=(n, *shape)).astype(ft["dtype"])
        episodes.append(Episode(frames=frames, task=tasks[i % len(tasks)]))
    return write_dataset(
        episodes, repo_id="local/fast", root=root, fps=80, features=features, show_progress=False
    )


def _vec(dim: int, dtype: str = "float32") -> dict:
    return {"dtype": dtype, "shape": (dim,), "names": None}


@pytest.fixture(scope="module")
def datasets(tmp_path_factory) -> dict[str, Path]:
    """A LeRobot-written state dataset; converter-written replay (reward/done/success, episodes shorter than
    the windows) and point-cloud datasets."""
    tmp = tmp_path_factory.mktemp("fast")
    replay = {
        OBS_STATE: _vec(7),
        OBS_ENV_STATE: _vec(5, "float64"),  # float64 columns come back as float32, as LeRobot returns them
        ACTION: _vec(3),
        NEXT_REWARD: _vec(1),
        NEXT_DONE: _vec(1, "bool"),
        NEXT_SUCCESS: _vec(1, "bool"),
    }
    cloud = {OBS_POINTCLOUD: {"dtype": "float32", "shape": (16, 3), "names": None}, OBS_STATE: _vec(4)}
    return {
        "state": make_state_dataset(
            tmp / "state", n_episodes=3, length=20, obs_dim=6, act_dim=3, tasks=("a", "b")
        ),
        "replay": _write(tmp / "replay", replay, [2, 3, 9, 14, 6], ["reach-v3", "push-v3"]),
        "pointcloud": _write(tmp / "pc", {**cloud, ACTION: _vec(3)}, [5, 3, 8], ["door"]),
    }


def _windows(root: Path, **policy) -> dict[str, list[float]]:
    return resolve_delta_timestamps(SODPConfig(**policy), LeRobotDatasetMetadata("local/fast", root=root))


def _edge_and_random_indices(ds, n_random: int = 10, seed: int = 0) -> list[int]:
    """The first and last `horizon` rows of every episode, then random rows."""
    episode = ds.columns["episode_index"].numpy()
    bounds = np.concatenate(([0], np.flatnonzero(np.diff(episode)) + 1, [len(ds)]))
    edges = set()
    for a, b in zip(bounds[:-1], bounds[1:]):
        edges |= {*range(a, min(a + 8, b)), *range(max(b - 8, a), b)}
    rand = np.random.default_rng(seed).integers(0, len(ds), n_random).tolist()
    return sorted(edges) + rand


def assert_same_item(ref: dict, got: dict, where: str = "") -> None:
    assert list(got) == list(ref), where
    for key, value in ref.items():
        if isinstance(value, str | list):  # `task`: a string per item, a list per batch
            assert got[key] == value, (where, key)
            continue
        assert got[key].dtype == value.dtype and got[key].shape == value.shape, (where, key)
        assert torch.equal(got[key], value), (where, key)


@pytest.mark.parametrize("kind", ["state", "replay", "pointcloud"])
def test_items_equal_lerobot_at_every_episode_edge(datasets, kind):
    root = datasets[kind]
    windows = _windows(root)
    assert set(windows) >= {OBS_STATE, ACTION}
    ref = LeRobotDataset("local/fast", root=root, delta_timestamps=windows)
    for storage in STORAGES:
        fast = FastLeRobotDataset("local/fast", root=root, delta_timestamps=windows, storage=storage)
        assert fast.columns.storage == storage
        assert (len(fast), fast.num_frames, fast.num_episodes) == (len(ref), ref.num_frames, ref.num_episodes)
        indices = _edge_and_random_indices(fast)
        for i in indices:
            assert_same_item(ref[i], fast[i], f"{kind} {storage} item {i}")
    assert any(bool(fast[i]["action_is_pad"].any()) for i in indices)  # the edges pad both ways
    assert any(bool(fast[i][f"{OBS_STATE}_is_pad"].any()) for i in indices)


def test_items_without_windows_and_for_an_episode_subset(datasets):
    root = datasets["replay"]
    ref = LeRobotDataset("local/fast", root=root)
    fast = FastLeRobotDataset("local/fast", root=root)
    for i in range(len(ref)):
        assert_same_item(ref[i], fast[i], f"item {i}")
    assert_same_item(ref[-1], fast[-1])
    windows = _windows(root, n_obs_steps=3, horizon=4, n_action_steps=2)
    ref = LeRobotDataset("local/fast", root=root, episodes=[3, 1], delta_timestamps=windows)
    fast = FastLeRobotDataset("local/fast", root=root, episodes=[3, 1], delta_timestamps=windows)
    assert fast.episodes == [3, 1] and len(fast) == len(ref) == 3 + 14
    assert fast.absolute_to_relative_idx == ref.absolute_to_relative_idx
    assert list(fast.absolute_to_relative_idx) == list(ref.absolute_to_relative_idx)
    for i in range(len(ref)):
        assert_same_item(ref[i], fast[i], f"item {i}")
    with pytest.raises(IndexError):
        fast[len(fast)]


def _lerobot_train_sampler(ds, sampler_cls, seed: int = 3):
    """The sampler lerobot-train builds for this dataset and SODP's default config."""
    return sampler_cls(
        ds.meta.episodes["dataset_from_index"],
        ds.meta.episodes["dataset_to_index"],
        episode_indices_to_use=ds.episodes,
        drop_n_last_frames=SODPConfig().drop_n_last_frames,
        shuffle=True,
        seed=seed,
        absolute_to_relative_idx=ds.absolute_to_relative_idx,
    )


@pytest.mark.parametrize("episodes", [None, [0, 2, 3, 4]])
def test_dataloader_batches_equal_lerobot(datasets, episodes):
    root = datasets["replay"]
    windows = _windows(root)
    ref = LeRobotDataset("local/fast", root=root, episodes=episodes, delta_timestamps=windows)
    fast = FastLeRobotDataset("local/fast", root=root, episodes=episodes, delta_timestamps=windows)
    loaders = [
        torch.utils.data.DataLoader(ds, batch_size=4, sampler=_lerobot_train_sampler(ds, cls))
        for ds, cls in [(ref, EpisodeAwareSampler), (fast, FastEpisodeAwareSampler)]
    ]
    # the fine-tuner's reg=pretrain loader
    seeded = [torch.Generator().manual_seed(1) for _ in range(2)]
    shuffled = [
        torch.utils.data.DataLoader(ds, batch_size=4, shuffle=True, generator=g)
        for ds, g in zip((ref, fast), seeded)
    ]
    n = 0
    for epoch in range(2):
        for pair in (loaders, shuffled):
            for want, got in zip(*pair, strict=True):
                assert_same_item(want, got, f"epoch {epoch} batch {n}")
                assert got[ACTION].is_contiguous() and got[ACTION].shape[:2] == (len(got["task"]), 8)
                n += 1
    assert n > 8


def test_spawned_workers_serve_the_same_batches(datasets):
    """lerobot-train's default loader: spawned workers, which get the columns in shared memory (memory) or
    map the cache (mmap), never a pickled copy."""
    root = datasets["pointcloud"]
    windows = _windows(root)
    for storage in STORAGES:
        fast = FastLeRobotDataset("local/fast", root=root, delta_timestamps=windows, storage=storage)
        if storage == "mmap":
            assert len(pickle.dumps(fast.columns)) < 1000
        sampler = torch.utils.data.SequentialSampler(fast)
        want = list(torch.utils.data.DataLoader(fast, batch_size=3, sampler=sampler))
        loader = torch.utils.data.DataLoader(
            fast, batch_size=3, sampler=sampler, num_workers=1, multiprocessing_context="spawn"
        )
        got = list(loader)
        assert len(got) == len(want) == 6
        for w, g in zip(want, got):
            assert_same_item(w, g, storage)
        if storage == "memory":
            assert fast.columns[OBS_POINTCLOUD].is_shared()


def test_fast_sampler_yields_lerobot_samplers_order():
    rng = np.random.default_rng(0)
    lengths = rng.integers(20, 80, 400)
    ends = np.cumsum(lengths)
    starts = ends - lengths
    use = sorted(rng.choice(400, 300, replace=False).tolist())
    kept = np.concatenate([np.arange(starts[e], ends[e]) for e in use])
    mapping = dict(zip(kept.tolist(), range(len(kept))))
    for kwargs in [
        {"shuffle": True, "seed": 1, "drop_n_last_frames": 3},
        {"shuffle": True, "episode_indices_to_use": use, "absolute_to_relative_idx": mapping},
        {"shuffle": False, "drop_n_first_frames": 2},
    ]:
        ref = EpisodeAwareSampler(starts.tolist(), ends.tolist(), **kwargs)
        fast = FastEpisodeAwareSampler(starts.tolist(), ends.tolist(), **kwargs)
        assert len(fast) == len(ref) > CHUNK  # several chunks
        for _ in range(2):
            assert list(fast) == list(ref)
        state = {"epoch": 5, "start_index": len(ref) - CHUNK - 17}
        ref.load_state_dict(state)
        fast.load_state_dict(state)
        assert list(fast) == list(ref)


def test_mmap_cache_is_built_once_per_selection(datasets, tmp_path):
    root = datasets["state"]
    first = FastLeRobotDataset("local/fast", root=root, storage="mmap")
    manifest = first.columns.cache_dir / "manifest.json"
    stamp = manifest.stat().st_mtime_ns
    again = FastLeRobotDataset("local/fast", root=root, storage="mmap")
    assert again.columns.cache_dir == first.columns.cache_dir and manifest.stat().st_mtime_ns == stamp
    subset = FastLeRobotDataset("local/fast", root=root, episodes=[1], storage="mmap")
    assert subset.columns.cache_dir != first.columns.cache_dir and len(subset) == 20
    assert sorted(p.name for p in cache_root().iterdir()) == sorted(
        [first.columns.cache_dir.name, subset.columns.cache_dir.name]
    )
    for i in (0, 19):
        assert_same_item(first[20 + i], subset[i])


def test_camera_datasets_fall_back_to_lerobot(tmp_path):
    features = {
        "observation.image": {"dtype": "image", "shape": (8, 8, 3), "names": ["height", "width", "channels"]},
        OBS_STATE: _vec(2),
        ACTION: _vec(2),
    }
    root = tmp_path / "cam"
    ds = LeRobotDataset.create("local/cam", fps=10, features=features, root=root, use_videos=False)
    for _ in range(2):
        for _ in range(3):
            frame = {"observation.image": np.zeros((8, 8, 3), np.uint8), OBS_STATE: np.zeros(2, np.float32)}
            ds.add_frame({**frame, ACTION: np.zeros(2, np.float32), "task": "t"})
        ds.save_episode()
    ds.finalize()
    got = make_pretrain_dataset("local/cam", root=root)
    assert type(got) is LeRobotDataset and len(got) == 6
    with pytest.raises(ValueError, match=r"observation\.image \(image\)"):
        FastLeRobotDataset("local/cam", root=root)


def test_lerobot_factory_builds_fast_datasets_inside_the_swap_only(datasets):
    """lerobot-sodp-train's swap: LeRobot's own factory (here its train/eval split) builds fast datasets."""
    root = datasets["replay"]
    cfg = TrainPipelineConfig(
        dataset=DatasetConfig(repo_id="local/fast", root=str(root), eval_split=0.4), policy=SODPConfig()
    )
    ref_train, ref_eval = factory.make_train_eval_datasets(cfg)
    with fast_pretrain_data():
        assert lerobot_train.EpisodeAwareSampler is FastEpisodeAwareSampler
        train, held_out = factory.make_train_eval_datasets(cfg)
    assert factory.LeRobotDataset is LeRobotDataset
    assert lerobot_train.EpisodeAwareSampler is EpisodeAwareSampler
    for ref, fast in [(ref_train, train), (ref_eval, held_out)]:
        assert type(fast) is FastLeRobotDataset and fast.episodes == ref.episodes
        for i in range(len(ref)):
            assert_same_item(ref[i], fast[i], f"item {i}")
    column = held_out.hf_dataset.data.column("task_index").to_numpy()
    assert column.tolist() == ref_eval.hf_dataset.data.column("task_index").to_numpy().tolist()


def test_rows_out_of_frame_order_are_refused(datasets, tmp_path):
    """LeRobot reads a window's frames at rows equal to their index: a reordered file is not served fast."""
    root = tmp_path / "reordered"
    shutil.copytree(datasets["state"], root)
    (path,) = sorted((root / "data").glob("*/*.parquet"))
    table = pq.read_table(path)
    pq.write_table(table.take(np.r_[20:40, 0:20, 40:60]), path)
    with pytest.raises(ValueError, match="not in frame-index order"):
        FastLeRobotDataset("local/fast", root=root)
