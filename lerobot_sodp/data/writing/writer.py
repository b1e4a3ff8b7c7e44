"""Fast LeRobotDataset v3 writer for whole episodes of non-image data.

LeRobot's `add_frame`/`save_episode` path validates every frame in Python, builds one `datasets.Dataset`
per episode and rewrites `info.json`/`stats.json` after each episode (its rate: docs/benchmarks.md,
"Converter"). Replay buffers hold tens of millions of transitions, so this module writes the same
v3 files directly with pyarrow (data parquet, `meta/info.json`, `meta/stats.json`, `meta/tasks.parquet`,
`meta/episodes/`), using LeRobot's schemas and `aggregate_stats` and per-episode stats equal to its
`compute_episode_stats` (`fast_stats`), so that `LeRobotDataset(repo_id, root=...)` reads it exactly as it
reads a dataset written frame by frame.

Everything is written to a temporary sibling folder that is moved into place only on success.
"""

from __future__ import annotations

import json
import logging
import shutil
from collections.abc import Iterable
from copy import deepcopy
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
from lerobot.datasets.compute_stats import aggregate_stats
from lerobot.datasets.dataset_metadata import CODEBASE_VERSION
from lerobot.datasets.feature_utils import create_empty_dataset_info, get_hf_features_from_features
from lerobot.datasets.io_utils import write_info, write_stats, write_tasks
from lerobot.datasets.utils import (
    DEFAULT_EPISODES_PATH,
    create_lerobot_dataset_card,
    update_chunk_file_indices,
)
from lerobot.utils.constants import DEFAULT_FEATURES
from lerobot.utils.feature_utils import _validate_feature_names
from lerobot.utils.utils import flatten_dict

from lerobot_sodp.data.writing.fast_stats import episode_stats
from lerobot_sodp.data.writing.staging import move_into_place, remove_stale_staging, staging_dir
from lerobot_sodp.outputs import refuse_existing
from lerobot_sodp.progress import progress

logger = logging.getLogger(__name__)

PROVENANCE_PATH = "meta/provenance.json"
# Per-episode stats are folded into the running dataset stats this many episodes at a time, so memory
# stays bounded on buffers with tens of thousands of episodes.
_STATS_FOLD_EVERY = 512
# Episode-metadata rows are flushed to parquet this many at a time.
_META_FLUSH_EVERY = 1000
# LeRobot's per-episode stats come out with the wrong shape for 1-frame episodes.
MIN_EPISODE_FRAMES = 2


@dataclass
class Episode:
    """One episode in feature-key form, ready to be written.

    frames: feature key -> array of shape (T, *feature_shape), e.g. "observation.state": (T, 39).
        Features of shape (1,) may be given as (T,) or (T, 1).
    task: the LeRobot task string of this episode (one per source task).
    """

    frames: dict[str, np.ndarray]
    task: str


def write_dataset(
    episodes: Iterable[Episode],
    *,
    repo_id: str,
    root: str | Path,
    fps: int,
    features: dict[str, dict],
    overwrite: bool = False,
    provenance: dict | None = None,
    robot_type: str | None = None,
    show_progress: bool = True,
    total: int | None = None,
) -> Path:
    """Write `episodes` as a LeRobotDataset v3 at `root` and return `root`.

    `features` uses LeRobot's feature format ({"observation.state": {"dtype": "float32", "shape": (39,),
    "names": [...]}, ...}) without LeRobot's default index features, which are added here. Only
    non-image features are supported. `provenance` (JSON-serialisable) is written to
    `meta/provenance.json` and into the dataset card `README.md`. `total` (episode count) only sizes the
    progress bar.

    Raises `ExistingOutputError` (a FileExistsError) if `root` exists and `overwrite` is False (checked
    before reading any episode), ValueError on an episode that does not match `features`. On any error
    nothing is left at `root` (and an existing `root` is untouched).
    """
    root = Path(root)
    refuse_existing(root, overwrite=overwrite, label="Output root ")
    root.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_staging(root)  # what a killed run of the same output left
    tmp = staging_dir(root)
    tmp.mkdir()
    try:
        _write_into(tmp, episodes, repo_id, fps, features, provenance, robot_type, show_progress, total)
        move_into_place(tmp, root)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return root


def full_features(features: dict[str, dict]) -> dict[str, dict]:
    """User features plus LeRobot's default index features, shapes as tuples (as LeRobot stores them)."""
    out = {**deepcopy(features), **DEFAULT_FEATURES}
    for key, ft in out.items():
        ft["shape"] = tuple(ft["shape"])
        if ft["dtype"] in ("image", "video"):
            raise NotImplementedError(
                f"Feature {key!r} has dtype {ft['dtype']!r}: the fast writer handles non-image features only."
            )
    _validate_feature_names(out)
    return out


def _write_into(
    out: Path,
    episodes: Iterable[Episode],
    repo_id: str,
    fps: int,
    features: dict[str, dict],
    provenance: dict | None,
    robot_type: str | None,
    show_progress: bool,
    total: int | None,
) -> None:
    feats = full_features(features)
    user_keys = [k for k in feats if k not in DEFAULT_FEATURES]
    schema = get_hf_features_from_features(feats).arrow_schema
    info = create_empty_dataset_info(CODEBASE_VERSION, fps, feats, use_videos=False, robot_type=robot_type)
    max_bytes = info.data_files_size_in_mb * 1024**2

    tasks: dict[str, int] = {}
    data = _RollingParquet(out, info.data_path, schema, max_bytes, info.chunks_size)
    meta = _EpisodeMetaWriter(out, max_bytes, info.chunks_size)
    stats_acc = _StatsAccumulator()
    total_frames = 0
    ep_index = 0
    bar = progress(episodes, desc=f"writing {repo_id}", unit="ep", total=total, disable=not show_progress)
    for episode in bar:
        arrays, length = _episode_arrays(episode, ep_index, user_keys, feats)
        task_index = tasks.setdefault(episode.task, len(tasks))
        arrays["timestamp"] = np.arange(length, dtype=np.int64) / fps  # float64, as add_frame computes it
        arrays["frame_index"] = np.arange(length, dtype=np.int64)
        arrays["episode_index"] = np.full(length, ep_index, dtype=np.int64)
        arrays["index"] = np.arange(total_frames, total_frames + length, dtype=np.int64)
        arrays["task_index"] = np.full(length, task_index, dtype=np.int64)

        ep_stats = episode_stats(arrays, feats)
        table = pa.Table.from_arrays([_to_arrow(arrays[f.name], f.type) for f in schema], schema=schema)
        chunk_idx, file_idx = data.write_episode(table)
        meta.add(
            {
                "episode_index": ep_index,
                "tasks": [episode.task],
                "length": length,
                "data/chunk_index": chunk_idx,
                "data/file_index": file_idx,
                "dataset_from_index": total_frames,
                "dataset_to_index": total_frames + length,
                **flatten_dict({"stats": ep_stats}),
            }
        )
        stats_acc.add(ep_stats)
        total_frames += length
        ep_index += 1
        bar.set_postfix(frames=total_frames)

    if ep_index == 0:
        raise ValueError(f"No episodes to write for {repo_id}: the input selected no episode.")
    data.close()
    meta.close()

    info.total_episodes = ep_index
    info.total_frames = total_frames
    info.total_tasks = len(tasks)
    info.splits = {"train": f"0:{ep_index}"}
    write_info(info, out)
    write_stats(stats_acc.result(), out)
    write_tasks(
        pd.DataFrame({"task_index": list(tasks.values())}, index=pd.Index(list(tasks), name="task")), out
    )
    if provenance is not None:
        (out / PROVENANCE_PATH).write_text(json.dumps(provenance, indent=2, default=str) + "\n")
    card = create_lerobot_dataset_card(
        dataset_info=info, repo_id=repo_id, license="apache-2.0", dataset_description=describe(provenance)
    )
    card.save(out / "README.md")


def describe(provenance: dict | None) -> str:
    """Markdown paragraph for the dataset card, listing the provenance keys."""
    if not provenance:
        return ""
    lines = ["Written by `lerobot-sodp` (lerobot_sodp.data.writing.writer). Provenance:", ""]
    lines += [f"- **{k}**: `{json.dumps(v, default=str)}`" for k, v in provenance.items()]
    return "\n".join(lines)


def _episode_arrays(
    episode: Episode, ep_index: int, user_keys: list[str], feats: dict[str, dict]
) -> tuple[dict[str, np.ndarray], int]:
    """Check one episode against the features and return its arrays cast to the feature dtypes."""
    where = f"episode {ep_index} (task {episode.task!r})"
    given = set(episode.frames)
    if given != set(user_keys):
        raise ValueError(
            f"{where}: features mismatch: missing {sorted(set(user_keys) - given)}, "
            f"unexpected {sorted(given - set(user_keys))}"
        )
    arrays: dict[str, np.ndarray] = {}
    length = None
    for key in user_keys:
        ft = feats[key]
        arr = np.asarray(episode.frames[key])
        shape = tuple(ft["shape"])
        if shape == (1,) and arr.ndim == 2 and arr.shape[1] == 1:
            arr = arr[:, 0]
        expected = arr.shape[:1] + (() if shape == (1,) else shape)
        if arr.ndim == 0 or arr.shape != expected:
            raise ValueError(f"{where}: feature {key!r} expected shape (T, *{shape}), got {arr.shape}")
        if length is None:
            length = arr.shape[0]
        elif arr.shape[0] != length:
            raise ValueError(f"{where}: feature {key!r} has {arr.shape[0]} frames, others have {length}")
        arrays[key] = arr.astype(ft["dtype"], copy=False)
    if length is None or length < MIN_EPISODE_FRAMES:
        raise ValueError(
            f"{where}: has {length} frame(s); LeRobot's per-episode stats need at least {MIN_EPISODE_FRAMES}."
        )
    return arrays, length


def _to_arrow(arr: np.ndarray, pa_type: pa.DataType) -> pa.Array:
    """Numpy (T, *shape) -> arrow array of the HF-datasets type LeRobot uses for that shape."""
    if isinstance(pa_type, pa.FixedSizeListType):
        values = pa.array(np.ascontiguousarray(arr).reshape(-1), type=pa_type.value_type)
        return pa.FixedSizeListArray.from_arrays(values, type=pa_type)
    if isinstance(pa_type, pa.ExtensionType):  # datasets.ArrayND: nested variable lists as storage
        storage = pa.array(np.ascontiguousarray(arr).reshape(-1))
        for dim in reversed(arr.shape[1:]):
            n = len(storage) // dim
            storage = pa.ListArray.from_arrays(
                pa.array(np.arange(0, (n + 1) * dim, dim, dtype=np.int32)), storage
            )
        return pa.ExtensionArray.from_storage(pa_type, storage.cast(pa_type.storage_type))
    return pa.array(arr, type=pa_type)


class _RollingParquet:
    """Data files `data/chunk-XXX/file-YYY.parquet`, one row group per episode (as LeRobot writes them),
    starting a new file when the next episode would pass the size limit."""

    def __init__(self, root: Path, path_template: str, schema: pa.Schema, max_bytes: int, chunks_size: int):
        self.root, self.template, self.schema = root, path_template, schema
        self.max_bytes, self.chunks_size = max_bytes, chunks_size
        self.chunk_idx, self.file_idx = 0, 0
        self.writer: pq.ParquetWriter | None = None
        self.bytes = 0

    def write_episode(self, table: pa.Table) -> tuple[int, int]:
        if self.writer is not None and self.bytes + table.nbytes >= self.max_bytes:
            self.close()
            self.chunk_idx, self.file_idx = update_chunk_file_indices(
                self.chunk_idx, self.file_idx, self.chunks_size
            )
        if self.writer is None:
            path = self.root / self.template.format(chunk_index=self.chunk_idx, file_index=self.file_idx)
            path.parent.mkdir(parents=True, exist_ok=True)
            self.writer = pq.ParquetWriter(
                path, schema=self.schema, compression="snappy", use_dictionary=True
            )
            self.bytes = 0
        self.writer.write_table(table)
        self.bytes += table.nbytes
        return self.chunk_idx, self.file_idx

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


class _EpisodeMetaWriter:
    """`meta/episodes/chunk-XXX/file-YYY.parquet` rows built exactly as LeRobotDatasetMetadata builds them."""

    def __init__(self, root: Path, max_bytes: int, chunks_size: int):
        self.root, self.max_bytes, self.chunks_size = root, max_bytes, chunks_size
        self.chunk_idx, self.file_idx = 0, 0
        self.writer: pq.ParquetWriter | None = None
        self.bytes = 0
        self.buffer: list[dict] = []

    def add(self, row: dict) -> None:
        self.buffer.append(row)
        if len(self.buffer) >= _META_FLUSH_EVERY:
            self.flush()

    def flush(self) -> None:
        if not self.buffer:
            return
        if self.writer is not None and self.bytes >= self.max_bytes:
            self._close_file()
            self.chunk_idx, self.file_idx = update_chunk_file_indices(
                self.chunk_idx, self.file_idx, self.chunks_size
            )
        columns: dict[str, list] = {}
        for row in self.buffer:
            row = {
                **row,
                "meta/episodes/chunk_index": self.chunk_idx,
                "meta/episodes/file_index": self.file_idx,
            }
            for key, val in row.items():
                columns.setdefault(key, []).append(val.tolist() if isinstance(val, np.ndarray) else val)
        table = pa.Table.from_pydict(columns)
        if self.writer is None:
            path = self.root / DEFAULT_EPISODES_PATH.format(
                chunk_index=self.chunk_idx, file_index=self.file_idx
            )
            path.parent.mkdir(parents=True, exist_ok=True)
            self.writer = pq.ParquetWriter(
                path, schema=table.schema, compression="snappy", use_dictionary=True
            )
            self.bytes = 0
        else:
            table = table.select(self.writer.schema.names).cast(self.writer.schema)
        self.writer.write_table(table)
        self.bytes += table.nbytes
        self.buffer.clear()

    def _close_file(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None

    def close(self) -> None:
        self.flush()
        self._close_file()


class _StatsAccumulator:
    """Dataset stats = LeRobot's count-weighted aggregation of the per-episode stats, folded in batches."""

    def __init__(self):
        self.total: dict | None = None
        self.pending: list[dict] = []

    def add(self, ep_stats: dict) -> None:
        self.pending.append(ep_stats)
        if len(self.pending) >= _STATS_FOLD_EVERY:
            self._fold()

    def _fold(self) -> None:
        if self.pending:
            parts = ([self.total] if self.total is not None else []) + self.pending
            self.total = aggregate_stats(parts)
            self.pending = []

    def result(self) -> dict:
        self._fold()
        return self.total
