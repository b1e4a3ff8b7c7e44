"""Corruption fuzz over every reader: a damaged source gets our SourceError naming the file, or converts to a
dataset LeRobot reads; never another exception, never a partial dataset or a leftover temporary folder."""

import shutil
from pathlib import Path

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from replay_data import write_flat, write_mtdiff
from test_dp3_zarr import make_store, write_store

from lerobot_sodp.data.sources.validate import SourceError
from lerobot_sodp.scripts.convert import ConvertConfig, convert

MUTATIONS = ("truncate", "dtype", "shape", "nonfinite", "empty", "drop_key", "string")
SEEDS = range(3)


def _mutate_arrays(arrays: dict[str, np.ndarray], kind: str, rng: np.random.Generator) -> dict:
    """One damaged copy of `arrays` (the key is picked at random)."""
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
        out[key] = np.array(["x"] * len(value))
    return out


def _truncate(path: Path, rng: np.random.Generator) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(rng.integers(1, len(data)))])


def _mtdiff(tmp: Path, kind: str, rng: np.random.Generator) -> list[str]:
    src = write_mtdiff(tmp / "in", {"reach-v2": [10, 10, 10]})
    target = tmp / "in" / "reach-v2" / f"{rng.integers(3)}.npz"
    if kind == "truncate":
        _truncate(target, rng)
    else:
        np.savez_compressed(target, **_mutate_arrays(src["reach-v2"][int(target.stem)], kind, rng))
    return ["--format=mtdiff", f"--input={tmp / 'in'}"]


def _flat(tmp: Path, kind: str, rng: np.random.Generator) -> list[str]:
    path = tmp / "in" / "reach-v3.npz"
    arrays = write_flat(path, [10, 10])
    if kind == "truncate":
        _truncate(path, rng)
    else:
        np.savez(path, **_mutate_arrays(arrays, kind, rng))
    return ["--format=flat", f"--input={path}"]


def _dp3_zarr(tmp: Path, kind: str, rng: np.random.Generator) -> list[str]:
    store = tmp / "hammer.zarr"
    arrays = make_store(store, 3)
    arrays.pop("data/img")
    if kind == "truncate":
        chunks = sorted(p for p in store.rglob("*") if p.is_file() and p.name != "zarr.json")
        _truncate(chunks[rng.integers(len(chunks))], rng)
    else:
        shutil.rmtree(store)
        write_store(store, 3, _mutate_arrays(arrays, kind, rng))
    return ["--format=dp3_zarr", f"--input={store}", "--task=hammer"]


READERS = {"mtdiff": _mtdiff, "flat": _flat, "dp3_zarr": _dp3_zarr}


def _config(args: list[str], root: Path) -> ConvertConfig:
    kw = dict(a.removeprefix("--").split("=", 1) for a in args)
    return ConvertConfig(**kw, repo_id="local/fuzz", root=root, progress=False)


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("kind", MUTATIONS)
@pytest.mark.parametrize("reader", sorted(READERS))
def test_damaged_source_gets_our_error_or_a_whole_dataset(tmp_path, reader, kind, seed):
    rng = np.random.default_rng([seed, MUTATIONS.index(kind), sorted(READERS).index(reader)])
    args = READERS[reader](tmp_path, kind, rng)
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
    ds = LeRobotDataset("local/fuzz", root=root)  # a mutation the reader accepts gives a whole dataset
    assert len(ds) > 0 and ds.meta.total_episodes > 0
    assert np.isfinite(ds[0]["action"].numpy()).all()
