"""The parquet columns of a LeRobotDataset as whole tensors, decoded once, in RAM or memory-mapped.

Each non-visual feature becomes one tensor of shape (num_rows, *shape) in the dtype LeRobot's `__getitem__`
returns for it (`torch.tensor` of the row's Python values: floats -> the default float dtype, integers ->
int64, bools -> bool), so a gather from it is bit-equal to LeRobot's item. Rows are those of the selected
episodes, in file order, as `LeRobotDataset.hf_dataset` holds them.

Storage (`storage=`, or `$LEROBOT_SODP_STORAGE` for the training command):
- `memory`: the columns are read from the parquet files into process memory at every open. DataLoader
  workers get them through torch's shared memory (the tensors move there when the dataset is sent to a
  spawned worker), so there is one copy however many workers run.
- `mmap`: the columns are written once to a cache of `.npy` files (`$LEROBOT_SODP_CACHE`, default
  `~/.cache/lerobot_sodp`, under `columns/<fingerprint>`; the fingerprint covers the parquet files' paths,
  sizes and mtimes, the features and the episode selection) and memory-mapped read-only; workers map the
  same files, and the OS pages in what is read, so a dataset larger than RAM trains. Later opens only map.
- `auto` (default): `memory` when the decoded columns take at most half of the RAM available (per local
  process under `LOCAL_WORLD_SIZE`) and at most half of the free space in /dev/shm (where workers' shared
  tensors live: Docker gives it 64 MB by default); `mmap` otherwise.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from lerobot_sodp.data.writing.staging import remove_stale_staging, staging_dir

logger = logging.getLogger(__name__)

STORAGES = ("auto", "memory", "mmap")
STORAGE_ENV = "LEROBOT_SODP_STORAGE"
CACHE_ENV = "LEROBOT_SODP_CACHE"
# `auto` keeps a dataset in RAM while it takes at most this share of the memory (and /dev/shm) left.
RAM_SHARE = 0.5
_CACHE_VERSION = 1
_MANIFEST = "manifest.json"


@dataclass(frozen=True)
class ColumnSpec:
    """One parquet column: its feature key, its per-row shape (() for scalars) and its output dtype."""

    key: str
    shape: tuple[int, ...]
    dtype: torch.dtype

    @property
    def numpy_dtype(self) -> np.dtype:
        return torch.empty((), dtype=self.dtype).numpy().dtype

    @property
    def row_bytes(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64)) * self.numpy_dtype.itemsize


def output_dtype(feature_dtype: str) -> torch.dtype | None:
    """The dtype `torch.tensor` gives a row's Python values of this feature dtype; None if not numeric."""
    try:
        kind = np.dtype(feature_dtype).kind
    except TypeError:
        return None
    return {"b": torch.bool, "i": torch.int64, "u": torch.int64, "f": torch.get_default_dtype()}.get(kind)


def parquet_files(root: Path) -> list[Path]:
    """The data files, in the order LeRobot's `load_nested_dataset` reads them."""
    files = sorted((Path(root) / "data").glob("*/*.parquet"))
    if not files:
        raise FileNotFoundError(f"No parquet file under {Path(root) / 'data'}")
    return files


def resolve_storage(storage: str | None) -> str:
    storage = storage or os.environ.get(STORAGE_ENV) or "auto"
    if storage not in STORAGES:
        raise ValueError(f"storage must be one of {STORAGES} (${STORAGE_ENV}), got {storage!r}")
    return storage


def cache_root() -> Path:
    return Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "lerobot_sodp").expanduser() / "columns"


def _available_ram() -> int:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


def _shm_free() -> float:
    try:
        st = os.statvfs("/dev/shm")
    except OSError:
        return float("inf")
    return st.f_bavail * st.f_frsize


def auto_storage(nbytes: int) -> str:
    """`memory` when the columns fit comfortably in RAM and in /dev/shm, else `mmap` (see the module doc)."""
    processes = max(int(os.environ.get("LOCAL_WORLD_SIZE", "1")), 1)
    budget = RAM_SHARE * min(_available_ram(), _shm_free()) / processes
    return "memory" if nbytes <= budget else "mmap"


class ColumnStore:
    """Columns by feature key, each a tensor (num_rows, *shape), in RAM (`memory`) or mapped (`mmap`)."""

    def __init__(self, columns: dict[str, torch.Tensor], storage: str, cache_dir: Path | None = None):
        self.columns = columns
        self.storage = storage
        self.cache_dir = cache_dir
        self.num_rows = len(next(iter(columns.values())))

    @classmethod
    def open(
        cls,
        root: Path,
        specs: list[ColumnSpec],
        episodes: list[int] | None = None,
        storage: str | None = None,
    ) -> ColumnStore:
        """The columns of the dataset at `root`, for the selected episodes' rows (all rows if None)."""
        storage = resolve_storage(storage)
        files = parquet_files(root)
        keep = None if episodes is None else np.unique(np.asarray(episodes, dtype=np.int64))
        masks = [_episode_mask(path, keep) for path in files]
        counts = [
            pq.ParquetFile(path).metadata.num_rows if mask is None else int(mask.sum())
            for path, mask in zip(files, masks)
        ]
        num_rows = sum(counts)
        if num_rows == 0:
            raise ValueError(f"{root}: no rows for episodes {episodes}")
        if storage == "auto":
            storage = auto_storage(num_rows * sum(s.row_bytes for s in specs))
        if storage == "memory":
            columns = {s.key: torch.empty((num_rows, *s.shape), dtype=s.dtype) for s in specs}
            _fill(files, masks, counts, specs, {k: t.numpy() for k, t in columns.items()})
            return cls(columns, "memory")
        cache_dir = cache_root() / _fingerprint(root, files, specs, keep)
        if not (cache_dir / _MANIFEST).exists():
            _build_cache(cache_dir, files, masks, counts, specs, num_rows)
        else:
            logger.info(f"Column cache found: {cache_dir}")
        return cls(_map_cache(cache_dir), "mmap", cache_dir)

    def __getitem__(self, key: str) -> torch.Tensor:
        return self.columns[key]

    @property
    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in self.columns.values())

    def __getstate__(self) -> dict:
        # Mapped columns travel as their cache folder (each process maps the same files); columns in RAM
        # travel as tensors, which torch's multiprocessing pickler moves to shared memory, not copies.
        if self.storage == "mmap":
            return {"storage": "mmap", "cache_dir": self.cache_dir}
        return {"storage": "memory", "columns": self.columns}

    def __setstate__(self, state: dict) -> None:
        columns = _map_cache(state["cache_dir"]) if state["storage"] == "mmap" else state["columns"]
        self.__init__(columns, state["storage"], state.get("cache_dir"))


def _episode_mask(path: Path, keep: np.ndarray | None) -> np.ndarray | None:
    if keep is None:
        return None
    episode = pq.ParquetFile(path).read(columns=["episode_index"]).column(0).to_numpy()
    return np.isin(episode, keep)


def column_to_numpy(column: pa.ChunkedArray, shape: tuple[int, ...]) -> np.ndarray:
    """An arrow column of scalars, fixed/variable lists or `datasets` ArrayND values -> (rows, *shape)."""
    if column.null_count:
        raise ValueError(f"column has {column.null_count} null values")
    parts = []
    for chunk in column.chunks:
        arr = chunk.storage if isinstance(chunk, pa.ExtensionArray) else chunk
        while (
            pa.types.is_list(arr.type)
            or pa.types.is_large_list(arr.type)
            or pa.types.is_fixed_size_list(arr.type)
        ):
            arr = arr.flatten()
        parts.append(arr.to_numpy(zero_copy_only=False))
    flat = parts[0] if len(parts) == 1 else np.concatenate(parts)
    return flat.reshape(len(column), *shape)


def _fill(
    files: list[Path],
    masks: list[np.ndarray | None],
    counts: list[int],
    specs: list[ColumnSpec],
    out: dict[str, np.ndarray],
) -> None:
    """Decode one column of one file at a time into the preallocated arrays (peak: one file's column)."""
    offset = 0
    for path, mask, count in zip(files, masks, counts):
        if count == 0:
            continue
        pf = pq.ParquetFile(path)
        for spec in specs:
            try:
                values = column_to_numpy(pf.read(columns=[spec.key]).column(0), spec.shape)
            except (ValueError, KeyError) as err:
                raise ValueError(f"{path}: column {spec.key!r} (shape {spec.shape}): {err}") from err
            out[spec.key][offset : offset + count] = values if mask is None else values[mask]
        offset += count


def _fingerprint(root: Path, files: list[Path], specs: list[ColumnSpec], keep: np.ndarray | None) -> str:
    source = {
        "version": _CACHE_VERSION,
        "root": str(Path(root).resolve()),
        "files": [[str(p.relative_to(root)), p.stat().st_size, p.stat().st_mtime_ns] for p in files],
        "columns": [[s.key, list(s.shape), str(s.dtype)] for s in specs],
        "episodes": None if keep is None else keep.tolist(),
    }
    return hashlib.sha256(json.dumps(source).encode()).hexdigest()[:24]


def _build_cache(
    cache_dir: Path,
    files: list[Path],
    masks: list[np.ndarray | None],
    counts: list[int],
    specs: list[ColumnSpec],
    num_rows: int,
) -> None:
    """Write the columns as .npy files into a temporary sibling, then rename it into place."""
    logger.info(f"Building the column cache {cache_dir} ({num_rows} rows)")
    cache_dir.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_staging(cache_dir)  # a build killed earlier (a live one of another rank is kept)
    tmp = staging_dir(cache_dir)
    tmp.mkdir()
    try:
        names = {s.key: f"col{i}.npy" for i, s in enumerate(specs)}
        arrays = {
            s.key: np.lib.format.open_memmap(
                tmp / names[s.key], mode="w+", dtype=s.numpy_dtype, shape=(num_rows, *s.shape)
            )
            for s in specs
        }
        _fill(files, masks, counts, specs, arrays)
        for arr in arrays.values():
            arr.flush()
        del arrays
        (tmp / _MANIFEST).write_text(json.dumps({"version": _CACHE_VERSION, "files": names}, indent=2))
        try:
            tmp.rename(cache_dir)
        except OSError:  # another process (an accelerate rank) finished the same cache first
            if not (cache_dir / _MANIFEST).exists():
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _map_cache(cache_dir: Path) -> dict[str, torch.Tensor]:
    cache_dir = Path(cache_dir)
    names = json.loads((cache_dir / _MANIFEST).read_text())["files"]
    with warnings.catch_warnings():
        # Read-only maps (torch warns that it cannot protect them): never written, so no page is ever
        # private to a process and a dataset larger than RAM costs no memory commitment.
        warnings.filterwarnings("ignore", message="The given NumPy array is not writable")
        return {key: torch.from_numpy(np.load(cache_dir / n, mmap_mode="r")) for key, n in names.items()}
