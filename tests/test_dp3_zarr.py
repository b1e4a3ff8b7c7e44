"""`lerobot-sodp-convert --format=dp3_zarr`: DP3 stores (zarr v2 and v3) -> LeRobotDataset, values exact."""

from pathlib import Path

import numpy as np
import pytest
import zarr
from helpers import LENGTHS, make_store, run_cli, write_store
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_sodp.constants import ACTION, NEXT_DONE, OBS_POINTCLOUD, OBS_STATE
from lerobot_sodp.data.sources.validate import SourceError
from lerobot_sodp.scripts.convert import ConvertConfig, convert


def _convert(store: Path, root: Path, task: str = "hammer", **kwargs) -> Path:
    cfg = ConvertConfig(
        format="dp3_zarr",
        input=str(store),
        task=task,
        repo_id="local/dp3",
        root=root,
        progress=False,
        **kwargs,
    )
    return convert(cfg)


@pytest.mark.parametrize(("zarr_format", "point_dim"), [(2, 3), (3, 6), (2, 6)])
def test_converts_with_exact_values(tmp_path, zarr_format, point_dim):
    store = tmp_path / "hammer.zarr"
    arrays = make_store(store, zarr_format)
    root = _convert(store, tmp_path / "ds", point_dim=point_dim)
    ds = LeRobotDataset("local/dp3", root=root)
    assert ds.meta.total_episodes == len(LENGTHS) and len(ds) == sum(LENGTHS)
    assert ds.fps == 100  # Adroit's control rate
    assert ds.meta.features[OBS_POINTCLOUD]["shape"] == (16, point_dim)
    for i in range(len(ds)):
        frame = ds[i]
        np.testing.assert_array_equal(
            frame[OBS_POINTCLOUD].numpy(), arrays["data/point_cloud"][i, :, :point_dim]
        )
        np.testing.assert_array_equal(frame[OBS_STATE].numpy(), arrays["data/state"][i])
        np.testing.assert_array_equal(frame[ACTION].numpy(), arrays["data/action"][i])
        assert frame["task"] == "hammer"
    ends = arrays["meta/episode_ends"]
    episodes = [int(ds[i]["episode_index"]) for i in range(len(ds))]
    assert episodes == [e for e, n in enumerate(LENGTHS) for _ in range(n)]
    done = np.array([bool(ds[i][NEXT_DONE]) for i in range(len(ds))])
    np.testing.assert_array_equal(np.flatnonzero(done), ends - 1)
    assert "zarr_format" in (root / "meta" / "provenance.json").read_text()


def test_cli_converts_a_v3_store(tmp_path):
    store = tmp_path / "door.zarr"
    make_store(store, 3, action_dim=28, channels=3)
    out = tmp_path / "ds"
    args = ["lerobot-sodp-convert", "--format=dp3_zarr", f"--input={store}", "--task=door", "--point_dim=3"]
    result = run_cli([*args, "--repo_id=local/door", f"--root={out}", "--progress=false"], timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    assert LeRobotDataset("local/door", root=out).meta.total_frames == sum(LENGTHS)


def _malformed(tmp_path: Path, change) -> Path:
    rng = np.random.default_rng(0)
    total = sum(LENGTHS)
    arrays = {
        "data/point_cloud": rng.normal(size=(total, 16, 6)).astype(np.float32),
        "data/state": rng.normal(size=(total, 24)).astype(np.float32),
        "data/action": rng.uniform(-1, 1, size=(total, 26)).astype(np.float32),
        "meta/episode_ends": np.cumsum(LENGTHS).astype(np.int64),
    }
    change(arrays)
    store = tmp_path / "hammer.zarr"
    write_store(store, 3, arrays)
    return store


def _set(key, value):
    return lambda arrays: arrays.__setitem__(key, value)


def _nan_in_last_episode(arrays):
    arrays["data/point_cloud"][-2, 3, 1] = np.nan


@pytest.mark.parametrize(
    ("change", "point_dim", "message"),
    [
        (lambda a: a.pop("data/state"), 3, r"missing array 'data/state'"),
        (lambda a: a.pop("meta/episode_ends"), 3, r"missing array 'meta/episode_ends'"),
        (_set("meta/episode_ends", np.array([5, 8, 11])), 3, r"ends at 11 but the data arrays have T=12"),
        (_set("meta/episode_ends", np.array([5, 6, 12])), 3, r"episode 1 1 frame\(s\)"),
        (_set("meta/episode_ends", np.array([5.0, 8.0, 12.0])), 3, r"expected a non-empty integer array"),
        (
            _set("data/point_cloud", np.zeros((12, 16, 3), np.float32)),
            6,
            r"has 3 channels per point but --point_dim=6",
        ),
        (
            _set("data/point_cloud", np.zeros((12, 16, 4), np.float32)),
            3,
            r"expected shape \(T, N, 3\) or \(T, N, 6\)",
        ),
        (
            _set("data/point_cloud", np.zeros((12, 48), np.float32)),
            3,
            r"expected shape \(T, N, 3\) or \(T, N, 6\)",
        ),
        (
            _set("data/action", np.zeros((12, 25), np.float32)),
            3,
            r"'data/action' expected shape \(T, 26\) \(Adroit",
        ),
        (_set("data/state", np.zeros((11, 24), np.float32)), 3, r"'data/state' has 11 frames but"),
        (_nan_in_last_episode, 3, r"'data/point_cloud' has a non-finite value at index \(10, 3, 1\)"),
    ],
)
def test_malformed_store_is_refused_with_no_output(tmp_path, change, point_dim, message):
    store = _malformed(tmp_path, change)
    root = tmp_path / "out" / "ds"
    with pytest.raises(SourceError, match=message) as err:
        _convert(store, root, point_dim=point_dim)
    assert str(store) in str(err.value)
    assert not root.exists()
    assert not root.parent.exists() or list(root.parent.iterdir()) == []  # no temporary folder left behind


def test_not_a_store_is_refused(tmp_path):
    (tmp_path / "empty.zarr").mkdir()
    with pytest.raises(SourceError, match="not a readable zarr"):
        _convert(tmp_path / "empty.zarr", tmp_path / "ds")
    with pytest.raises(SourceError, match="no such zarr store"):
        _convert(tmp_path / "missing.zarr", tmp_path / "ds")
    assert not (tmp_path / "ds").exists()


def test_adroit_sac_records_point_clouds_for_a_first_30_percent_split(tmp_path):
    """SAC acts on the flat state; its zarr converts, and `first:0.3` keeps the earliest episodes."""
    from lerobot_sodp.constants import NEXT_REWARD, NEXT_SUCCESS
    from lerobot_sodp.data.collection.adroit_sac import train_sac_pointcloud
    from lerobot_sodp.data.collection.sac import SACSettings
    from lerobot_sodp.envs.adroit_config import AdroitEnvConfig

    env = AdroitEnvConfig(task="pen", episode_length=10, n_points=32).make_single_env()
    settings = SACSettings(backend="sb3", train_freq=1, learning_starts=20, batch_size=16)
    store = train_sac_pointcloud(
        env, "pen", tmp_path / "sac", steps=61, seed=0, settings=settings, progress=False
    )
    group = zarr.open_group(str(store), mode="r")
    ends = group["meta/episode_ends"][:]
    np.testing.assert_array_equal(ends, [10, 20, 30, 40, 50, 60])  # the 61st, dangling transition is dropped
    assert group["data/point_cloud"].shape == (60, 32, 3) and group["data/state"].shape == (60, 24)
    flat = np.load(tmp_path / "sac" / "pen.npz")
    np.testing.assert_array_equal(group["data/action"][:], flat["actions"][:60])
    np.testing.assert_array_equal(group["data/full_state"][:], flat["observations"][:60])
    # row t's hand state is the one SAC's observation t was taken at: the first 24 entries of the pen obs
    np.testing.assert_array_equal(group["data/state"][:], flat["observations"][:60, :24])

    root = _convert(store, tmp_path / "ds", task="pen", select="first:0.3")
    ds = LeRobotDataset("local/dp3", root=root)
    assert ds.meta.total_episodes == 1 and len(ds) == 10  # 30% of 60 transitions, whole episodes
    assert NEXT_REWARD in ds.meta.features and NEXT_SUCCESS in ds.meta.features
    np.testing.assert_array_equal(ds[3][OBS_POINTCLOUD].numpy(), group["data/point_cloud"][3])
