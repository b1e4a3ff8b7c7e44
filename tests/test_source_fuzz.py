"""Corruption fuzz over every reader: a damaged source gets our SourceError naming the file, or converts to a
dataset LeRobot reads; never another exception, never a partial dataset or a leftover temporary folder."""

import os
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import make_store, write_store
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from replay_data import write_flat, write_mtdiff

from lerobot_sodp.data.sources.validate import SourceError
from lerobot_sodp.scripts.convert import ConvertConfig, convert

MUTATIONS = ("truncate", "dtype", "shape", "nonfinite", "empty", "drop_key", "string")
SEEDS = range(3)
# Damage no reader may convert: an empty array, a missing key, strings for numbers; only the keys a reader
# does without (success flags, next observations) may be dropped. A NaN or inf converts only where it is in
# values the dataset leaves out (a point cloud's colours): no dataset holds one.
REFUSED = ("empty", "drop_key", "string")
OPTIONAL_KEYS = ("success", "next_observations")


def _mutate_arrays(arrays: dict[str, np.ndarray], kind: str, rng: np.random.Generator) -> tuple[dict, str]:
    """One damaged copy of `arrays` and the key damaged (picked at random)."""
    out = {k: np.array(v) for k, v in arrays.items()}
    key = sorted(out)[rng.integers(len(out))]
    value = out[key]
    if kind == "dtype":
        out[key] = value.astype([np.int8, np.float64, np.bool_, np.complex64][rng.integers(4)])
    elif kind == "shape":
        choices = [
            value[..., :-1] if value.ndim > 1 else value[:, None].repeat(2, 1),
            value.reshape(-1),
            value.T,
        ]
        out[key] = choices[rng.integers(len(choices))]
    elif kind == "nonfinite":
        flat = value.astype(np.float32).reshape(-1)
        flat[rng.integers(flat.size)] = [np.nan, np.inf, -np.inf][rng.integers(3)]
        out[key] = flat.reshape(value.shape)
    elif kind == "empty":
        out[key] = value[:0]
    elif kind == "drop_key":
        del out[key]
    elif kind == "string":
        out[key] = np.full(value.shape, "x")
    return out, key


def _truncate(path: Path, rng: np.random.Generator) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(rng.integers(1, len(data)))])


def _mtdiff(tmp: Path, kind: str, rng: np.random.Generator) -> tuple[list[str], str | None]:
    src = write_mtdiff(tmp / "in", {"reach-v2": [10, 10, 10]})
    target = tmp / "in" / "reach-v2" / f"{rng.integers(3)}.npz"
    key = None
    if kind == "truncate":
        _truncate(target, rng)
    else:
        damaged, key = _mutate_arrays(src["reach-v2"][int(target.stem)], kind, rng)
        np.savez_compressed(target, **damaged)
    return ["--format=mtdiff", f"--input={tmp / 'in'}"], key


def _flat(tmp: Path, kind: str, rng: np.random.Generator) -> tuple[list[str], str | None]:
    path = tmp / "in" / "reach-v3.npz"
    arrays = write_flat(path, [10, 10])
    key = None
    if kind == "truncate":
        _truncate(path, rng)
    else:
        damaged, key = _mutate_arrays(arrays, kind, rng)
        np.savez(path, **damaged)
    return ["--format=flat", f"--input={path}"], key


def _dp3_zarr(tmp: Path, kind: str, rng: np.random.Generator) -> tuple[list[str], str | None]:
    store = tmp / "hammer.zarr"
    arrays = make_store(store, 3)
    arrays.pop("data/img")
    key = None
    if kind == "truncate":
        chunks = sorted(p for p in store.rglob("*") if p.is_file() and p.name != "zarr.json")
        _truncate(chunks[rng.integers(len(chunks))], rng)
    else:
        shutil.rmtree(store)
        damaged, key = _mutate_arrays(arrays, kind, rng)
        write_store(store, 3, damaged)
    return ["--format=dp3_zarr", f"--input={store}", "--task=hammer"], key


SB3_ARRAYS = ("observations", "actions", "rewards", "dones")


def sb3_buffer(n_envs: int = 2, rows: int = 12, steps: int = 30, seed: int = 0):
    """A wrapped-around SB3 ReplayBuffer (`rows` per env, the oldest overwritten), episodes of 7 steps."""
    from gymnasium import spaces
    from stable_baselines3.common.buffers import ReplayBuffer

    rng = np.random.default_rng(seed)
    obs_space = spaces.Box(-10, 10, (39,), np.float32)
    buf = ReplayBuffer(rows * n_envs, obs_space, spaces.Box(-1, 1, (4,), np.float32), "cpu", n_envs=n_envs)
    for t in range(steps):
        obs = rng.normal(size=(n_envs, 39)).astype(np.float32)
        act = rng.uniform(-1, 1, (n_envs, 4)).astype(np.float32)
        done = np.full(n_envs, t % 7 == 6, np.float32)
        buf.add(obs, obs, act, rng.normal(size=n_envs).astype(np.float32), done, [{}] * n_envs)
    return buf


def _sb3(tmp: Path, kind: str, rng: np.random.Generator) -> tuple[list[str], str | None]:
    path = tmp / "buffer.pkl"
    buf = sb3_buffer()
    key = None
    if kind != "truncate":
        damaged, key = _mutate_arrays({k: getattr(buf, k) for k in SB3_ARRAYS}, kind, rng)
        for key in SB3_ARRAYS:
            if key in damaged:
                setattr(buf, key, damaged[key])
            else:
                delattr(buf, key)
    _pickle(path, buf)
    if kind == "truncate":
        _truncate(path, rng)
    return _sb3_args(path), key


def _pickle(path: Path, obj) -> None:
    path.write_bytes(pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL))  # as SB3's save_to_pkl


def _sb3_args(path: Path) -> list[str]:
    return ["--format=sb3", f"--input={path}", "--trust_pickle=true", "--task=reach-v3"]


READERS = {"mtdiff": _mtdiff, "flat": _flat, "dp3_zarr": _dp3_zarr, "sb3": _sb3}


def _config(args: list[str], root: Path) -> ConvertConfig:
    kw = dict(a.removeprefix("--").split("=", 1) for a in args)
    kw = {k: {"true": True, "false": False}.get(v, v) for k, v in kw.items()}
    return ConvertConfig(**kw, repo_id="local/fuzz", root=root, progress=False)


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("kind", MUTATIONS)
@pytest.mark.parametrize("reader", sorted(READERS))
def test_damaged_source_gets_our_error_or_a_whole_dataset(tmp_path, reader, kind, seed):
    rng = np.random.default_rng([seed, MUTATIONS.index(kind), sorted(READERS).index(reader)])
    args, key = READERS[reader](tmp_path, kind, rng)
    out = tmp_path / "out"
    out.mkdir()
    root = out / "ds"
    try:
        convert(_config(args, root))
    except SourceError as err:
        source = args[1].removeprefix("--input=")
        assert source in str(err), f"the error does not name the source file: {err}"
        assert list(out.iterdir()) == []  # no dataset, no temporary folder
        return
    except Exception as err:  # noqa: BLE001  (any other exception is the failure this test looks for)
        pytest.fail(f"{reader}/{kind}: {type(err).__name__} instead of a SourceError: {err}")
    if kind in REFUSED:
        assert kind == "drop_key" and key.rsplit("/", 1)[-1] in OPTIONAL_KEYS, f"{kind} of '{key}' converted"
    ds = LeRobotDataset("local/fuzz", root=root)  # a mutation the reader accepts gives a whole dataset
    assert len(ds) > 0 and ds.meta.total_episodes > 0
    for i in range(len(ds)):
        for name, value in ds[i].items():
            if isinstance(value, torch.Tensor) and value.is_floating_point():
                assert torch.isfinite(value).all(), f"{kind} of '{key}': frame {i} '{name}' is not finite"


def _refused(tmp_path: Path, path: Path, *needles: str) -> str:
    """Convert `path` as sb3; it must end in a SourceError naming the file and `needles`, writing nothing."""
    out = tmp_path / "out"
    out.mkdir()
    with pytest.raises(SourceError) as exc:
        convert(_config(_sb3_args(path), out / "ds"))
    for needle in (str(path), *needles):
        assert needle in str(exc.value)
    assert list(out.iterdir()) == []
    return str(exc.value)


def test_sb3_clean_buffer_converts(tmp_path):
    """The fuzz's control: the undamaged buffer converts; a wrapped buffer's one-step oldest episode is
    dropped (at 32 steps the oldest row, step 20, ends an episode whose start was overwritten)."""
    path = tmp_path / "buffer.pkl"
    buf = sb3_buffer(steps=32)
    _pickle(path, buf)
    convert(_config(_sb3_args(path), tmp_path / "ds"))
    ds = LeRobotDataset("local/fuzz", root=tmp_path / "ds")
    lengths = [ds.meta.episodes[i]["length"] for i in range(ds.num_episodes)]
    assert lengths == [7, 7, 4, 4]  # steps 21-27 then 28-31, env 0 before env 1 at each start
    np.testing.assert_array_equal(ds[0]["observation.state"].numpy(), buf.observations[(buf.pos + 1) % 12, 0])


@pytest.mark.parametrize(
    ("key", "value"),
    [("pos", -1), ("pos", 13), ("pos", 2.5), ("pos", "3"), ("pos", True), ("pos", None)]
    + [("buffer_size", 0), ("buffer_size", 11), ("buffer_size", 10**9), ("full", "yes"), ("full", None)],
)
def test_sb3_bad_bookkeeping_gets_our_error(tmp_path, key, value):
    buf = sb3_buffer()
    setattr(buf, key, value)
    _pickle(tmp_path / "buffer.pkl", buf)
    _refused(tmp_path, tmp_path / "buffer.pkl", f"'{key}'" if key != "buffer_size" else "buffer_size")


def test_sb3_one_transition_buffer_gets_our_error(tmp_path):
    _pickle(tmp_path / "buffer.pkl", sb3_buffer(steps=1))
    _refused(tmp_path, tmp_path / "buffer.pkl", "no episode of at least 2 transitions")


class _Payload:
    """Unpickles as a call to os.system: what a hostile "replay buffer" would hide."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


@pytest.mark.parametrize("where", ["top", "attribute", "array"])
def test_sb3_pickle_naming_another_global_is_refused(tmp_path, where):
    marker = tmp_path / "ran"
    payload = _Payload(marker)
    if where == "top":
        obj = payload
    else:
        obj = sb3_buffer()
        if where == "attribute":
            obj.device = payload
        else:
            obj.rewards = np.array([[payload, 0.0]] * 12, dtype=object)
    _pickle(tmp_path / "buffer.pkl", obj)
    msg = _refused(tmp_path, tmp_path / "buffer.pkl", f"'{os.system.__module__}.system'", "refused")
    assert not marker.exists(), msg


def test_sb3_dict_buffer_gets_our_error(tmp_path):
    from gymnasium import spaces
    from stable_baselines3.common.buffers import DictReplayBuffer

    box = spaces.Box(-1, 1, (4,), np.float32)
    _pickle(tmp_path / "buffer.pkl", DictReplayBuffer(8, spaces.Dict({"state": box}), box, "cpu"))
    _refused(tmp_path, tmp_path / "buffer.pkl", "DictReplayBuffer")
