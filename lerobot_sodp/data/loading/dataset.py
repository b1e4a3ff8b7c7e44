"""FastLeRobotDataset: LeRobotDataset's items for state, point-cloud and reward/done data, a batch per gather.

`LeRobotDataset.__getitem__` reads one Arrow row, then one row per delta-timestamp step and key, in Python:
milliseconds per item, far slower than SODP's planner trains. Here every column is one tensor
(`columns.ColumnStore`: in RAM or memory-mapped), and a whole batch's windows are a few tensor index
operations: the same clamped query rows and `*_is_pad` flags LeRobot computes from the episode bounds in
`meta.episodes`, the same keys in the same order, dtypes and shapes, `task` from `meta.tasks`. Indices are
rows of the selected episodes, as in LeRobot, and `absolute_to_relative_idx` maps frame indices to them.

`make_pretrain_dataset` takes `LeRobotDataset`'s arguments and returns a LeRobotDataset itself for what this
class does not serve: image or video features, language columns, non-numeric features, LeRobot-only options.
"""

from __future__ import annotations

import logging
import operator
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import datasets
import numpy as np
import torch
from lerobot.configs import DEFAULT_DEPTH_UNIT
from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
from lerobot.datasets.feature_utils import (
    check_delta_timestamps,
    get_delta_indices,
    get_hf_features_from_features,
)
from lerobot.datasets.language import LANGUAGE_COLUMNS
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_sodp.data.loading.collate import BatchRow, batch_rows
from lerobot_sodp.data.loading.columns import ColumnSpec, ColumnStore, output_dtype
from lerobot_sodp.data.local import require_local_dataset

logger = logging.getLogger(__name__)


def unsupported_features(meta: LeRobotDatasetMetadata) -> list[str]:
    """Features FastLeRobotDataset does not serve (it then falls back to LeRobotDataset), with why."""
    out = []
    for key, ft in meta.features.items():
        if key in LANGUAGE_COLUMNS:
            out.append(f"{key} (language column)")
        elif ft["dtype"] in ("image", "video"):
            out.append(f"{key} ({ft['dtype']})")
        elif output_dtype(ft["dtype"]) is None:
            out.append(f"{key} (dtype {ft['dtype']})")
    return out


def column_specs(features: dict[str, dict]) -> list[ColumnSpec]:
    """The columns in `hf_dataset`'s order, with the per-row shape LeRobot's item has (() for shape (1,))."""
    hf = get_hf_features_from_features(features)
    specs = []
    for key, ft in hf.items():
        shape = () if isinstance(ft, datasets.Value) else tuple(features[key]["shape"])
        specs.append(ColumnSpec(key, shape, output_dtype(features[key]["dtype"])))
    return specs


class EpisodeRowMap(Mapping):
    """Frame index -> row of the loaded episodes: LeRobot's `absolute_to_relative_idx` without a dict entry
    per frame. Rows of an episode are contiguous and in frame order (FastLeRobotDataset checks it)."""

    def __init__(self, abs_starts: np.ndarray, row_starts: np.ndarray, lengths: np.ndarray):
        self._runs = (abs_starts, row_starts, lengths)  # in row order, for iteration
        order = np.argsort(abs_starts, kind="stable")
        self._abs, self._rows, self._lengths = abs_starts[order], row_starts[order], lengths[order]
        self._total = int(lengths.sum())

    def rows(self, absolute: np.ndarray) -> np.ndarray:
        """Vectorised lookup; KeyError if a frame is not in the loaded episodes."""
        absolute = np.asarray(absolute, dtype=np.int64)
        run = np.searchsorted(self._abs, absolute, side="right") - 1
        offset = absolute - self._abs[np.maximum(run, 0)]
        missing = (run < 0) | (offset >= self._lengths[np.maximum(run, 0)])
        if missing.any():
            raise KeyError(int(absolute[np.flatnonzero(missing)[0]]))
        return self._rows[run] + offset

    def __getitem__(self, absolute: int) -> int:
        return int(self.rows(np.array([absolute]))[0])

    def __iter__(self) -> Iterator[int]:
        for start, _, length in zip(*self._runs):
            yield from range(int(start), int(start + length))

    def __len__(self) -> int:
        return self._total


def _episode_runs(
    episode: np.ndarray, index: np.ndarray, ep_from: np.ndarray, ep_to: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | str:
    """(first row, episode, length) of each run of rows, or why the rows are not whole, ordered episodes."""
    n = len(episode)
    change = np.flatnonzero(episode[1:] != episode[:-1]) + 1
    starts = np.concatenate(([0], change))
    lengths = np.diff(np.concatenate((starts, [n])))
    eps = episode[starts]
    if len(np.unique(eps)) != len(eps):
        return "an episode's rows are split into several runs"
    if eps.min() < 0 or eps.max() >= len(ep_from):
        return "an episode_index is not in meta/episodes"
    spans = np.array_equal(index[starts], ep_from[eps]) and np.array_equal(lengths, ep_to[eps] - ep_from[eps])
    if not spans:
        return "an episode's rows do not span its dataset_from_index..dataset_to_index"
    steps = np.diff(index)
    steps[change - 1] = 1
    if not (steps == 1).all():
        return "an episode's frame indices are not consecutive"
    return starts, eps, lengths


class FastLeRobotDataset(torch.utils.data.Dataset):
    """A LeRobotDataset of non-visual features served from whole columns, batched by `__getitems__`.

    Arguments as `LeRobotDataset`'s; `storage` is `columns.ColumnStore`'s (`auto`, `memory`, `mmap`) and
    `meta` an already loaded `LeRobotDatasetMetadata` of the same dataset.
    """

    def __init__(
        self,
        repo_id: str,
        root: str | Path | None = None,
        episodes: list[int] | None = None,
        delta_timestamps: dict[str, list[float]] | None = None,
        tolerance_s: float = 1e-4,
        revision: str | None = None,
        storage: str | None = None,
        meta: LeRobotDatasetMetadata | None = None,
    ):
        super().__init__()
        self.repo_id = repo_id
        self.meta = meta if meta is not None else LeRobotDatasetMetadata(repo_id, root, revision)
        unsupported = unsupported_features(self.meta)
        if unsupported:
            raise ValueError(
                f"{repo_id}: FastLeRobotDataset serves non-visual numeric features only; use LeRobotDataset "
                f"(or make_pretrain_dataset, which falls back to it) for {unsupported}"
            )
        self.episodes = episodes
        self.delta_timestamps = delta_timestamps
        self.tolerance_s = tolerance_s
        self.delta_indices = None
        if delta_timestamps is not None:
            check_delta_timestamps(delta_timestamps, self.meta.fps, tolerance_s)
            self.delta_indices = get_delta_indices(delta_timestamps, self.meta.fps)
        self.root = _local_data_root(self.meta, root, episodes, revision)
        self.revision = self.meta.revision
        self.image_transforms = None
        self._hf_dataset = None

        self._specs = column_specs(self.meta.features)
        missing = sorted(set(self.delta_indices or {}) - {s.key for s in self._specs})
        if missing:
            raise ValueError(f"delta_timestamps names {missing}, which are not features of {repo_id}")
        self.columns = ColumnStore.open(self.root, self._specs, episodes, storage)
        logger.info(
            f"{repo_id}: {self.columns.num_rows} frames, {self.columns.nbytes / 2**20:.0f} MiB of columns "
            f"({self.columns.storage})"
        )
        ep_from = np.asarray(self.meta.episodes["dataset_from_index"], dtype=np.int64)
        ep_to = np.asarray(self.meta.episodes["dataset_to_index"], dtype=np.int64)
        self._ep_from, self._ep_to = torch.from_numpy(ep_from), torch.from_numpy(ep_to)
        self._row_map = self._check_layout(ep_from, ep_to)
        # Keys with the same steps (every observation key) share one window: key -> steps, steps -> deltas.
        self._window_of = {k: tuple(v) for k, v in (self.delta_indices or {}).items()}
        self._windows = {w: torch.tensor(w, dtype=torch.int64) for w in self._window_of.values()}
        self._task_names = list(self.meta.tasks.index) if self.meta.tasks is not None else []

    def _check_layout(self, ep_from: np.ndarray, ep_to: np.ndarray) -> EpisodeRowMap | None:
        """Rows must be whole episodes in frame order, all the selected ones (and, with no selection, the
        frame index equal to the row), so that LeRobot's query rows are this row plus an offset."""
        episode, index = self.columns["episode_index"].numpy(), self.columns["index"].numpy()
        runs = _episode_runs(episode, index, ep_from, ep_to)
        problem = runs if isinstance(runs, str) else None
        if problem is None:
            starts, eps, lengths = runs
            wanted = np.arange(len(ep_from)) if self.episodes is None else np.unique(self.episodes)
            if not np.array_equal(np.sort(eps), wanted):
                problem = f"the data files hold {len(eps)} of the {len(wanted)} selected episodes"
            elif self.episodes is None and not np.array_equal(starts, ep_from[eps]):
                problem = "the rows are not in frame-index order"
        if problem is not None:
            raise ValueError(f"{self.root}: {problem}; this layout is only readable by LeRobotDataset")
        if self.episodes is None:
            return None
        return EpisodeRowMap(ep_from[eps], starts, lengths)

    # ---- LeRobotDataset's attributes that lerobot-train and the fine-tuner read

    @property
    def fps(self) -> int:
        return self.meta.fps

    @property
    def features(self) -> dict[str, dict]:
        return self.meta.features

    @property
    def num_frames(self) -> int:
        return self.columns.num_rows

    @property
    def num_episodes(self) -> int:
        return len(self.episodes) if self.episodes is not None else self.meta.total_episodes

    @property
    def absolute_to_relative_idx(self) -> EpisodeRowMap | None:
        return self._row_map

    @property
    def hf_dataset(self):
        """LeRobot's Arrow table of these rows, loaded on first use (lerobot-train's eval split reads it)."""
        if self._hf_dataset is None:
            from lerobot.datasets.io_utils import hf_transform_to_torch, load_nested_dataset

            features = get_hf_features_from_features(self.meta.features)
            hf = load_nested_dataset(self.root / "data", features=features, episodes=self.episodes)
            hf.set_transform(hf_transform_to_torch)
            self._hf_dataset = hf
        return self._hf_dataset

    def __len__(self) -> int:
        return self.num_frames

    def __repr__(self) -> str:
        return (
            f"{self.__class__.__name__}(repo_id={self.repo_id!r}, episodes={self.num_episodes}, "
            f"frames={self.num_frames}, storage={self.columns.storage!r}, features={list(self.features)})"
        )

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_hf_dataset": None}

    # ---- Items

    def gather(self, rows: torch.Tensor) -> dict[str, Any]:
        """The batch of items at these rows: values (B, ...) as LeRobot's items stacked, `task` a list."""
        cols = self.columns
        absolute = cols["index"][rows]
        # LeRobot's query: frame + delta clamped to the episode, padded where it falls outside; as a row,
        # that frame's row plus the same offset (the rows of an episode are contiguous, in frame order).
        windows: dict[tuple[int, ...], tuple[torch.Tensor, torch.Tensor]] = {}
        if self._windows:
            episode = cols["episode_index"][rows]
            start, end = self._ep_from[episode][:, None], self._ep_to[episode][:, None]
            for steps, delta in self._windows.items():
                query = absolute[:, None] + delta[None, :]
                pad = (query < start) | (query >= end)
                clamped = torch.minimum(torch.maximum(query, start), end - 1)
                windows[steps] = (rows[:, None] + (clamped - absolute[:, None]), pad)
        out: dict[str, Any] = {}
        for spec in self._specs:
            steps = self._window_of.get(spec.key)
            out[spec.key] = cols[spec.key][rows if steps is None else windows[steps][0]]
        for key, steps in self._window_of.items():
            out[f"{key}_is_pad"] = windows[steps][1]
        out["task"] = [self._task_names[t] for t in cols["task_index"][rows].tolist()]
        return out

    def _rows(self, indices) -> torch.Tensor:
        rows = torch.as_tensor(indices, dtype=torch.int64).reshape(-1)
        n = len(self)
        if len(rows) and (int(rows.min()) < -n or int(rows.max()) >= n):
            raise IndexError(f"index out of range for {n} frames")
        return torch.where(rows < 0, rows + n, rows)

    def __getitem__(self, idx: int | slice) -> dict | list[dict]:
        if isinstance(idx, slice):
            return [self[i] for i in range(*idx.indices(len(self)))]
        batch = self.gather(self._rows([operator.index(idx)]))
        return {key: value[0] for key, value in batch.items()}

    def __getitems__(self, indices: list[int]) -> list[BatchRow]:
        """One gather for a DataLoader batch; the rows collate back to it (see `collate`)."""
        return batch_rows(self.gather(self._rows(indices)), len(indices))


def _local_data_root(
    meta: LeRobotDatasetMetadata, root: str | Path | None, episodes: list[int] | None, revision: str | None
) -> Path:
    """The dataset root once the selected episodes' data files are local, downloaded by LeRobot if not."""
    chunks = np.asarray(meta.episodes["data/chunk_index"], dtype=np.int64)
    files = np.asarray(meta.episodes["data/file_index"], dtype=np.int64)
    selected = slice(None) if episodes is None else np.asarray(episodes, dtype=np.int64)
    pairs = set(zip(chunks[selected].tolist(), files[selected].tolist()))
    paths = [meta.root / meta.data_path.format(chunk_index=c, file_index=f) for c, f in pairs]
    if all(p.exists() for p in paths):
        return Path(meta.root)
    logger.info(f"{meta.repo_id}: data files missing under {meta.root}; LeRobotDataset downloads them")
    return Path(LeRobotDataset(meta.repo_id, root=root, episodes=episodes, revision=revision).root)


def make_pretrain_dataset(
    repo_id: str,
    root: str | Path | None = None,
    episodes: list[int] | None = None,
    image_transforms=None,
    delta_timestamps: dict[str, list[float]] | None = None,
    tolerance_s: float = 1e-4,
    revision: str | None = None,
    video_backend: str | None = None,
    return_uint8: bool = False,
    depth_output_unit: str = DEFAULT_DEPTH_UNIT,
    storage: str | None = None,
    **lerobot_only,
) -> FastLeRobotDataset | LeRobotDataset:
    """`LeRobotDataset(...)`'s signature: a FastLeRobotDataset where it serves the data, else LeRobotDataset.

    `image_transforms`, `video_backend`, `return_uint8` and `depth_output_unit` only act on camera features,
    which the fast path never has; any other LeRobotDataset option (`lerobot_only`) selects LeRobotDataset.
    """
    require_local_dataset(root, repo_id)
    meta = LeRobotDatasetMetadata(repo_id, root=root, revision=revision)
    why = unsupported_features(meta) + [f"option {k}" for k in lerobot_only]
    if why:
        logger.info(f"{repo_id}: LeRobotDataset's own loading for {why}")
        return LeRobotDataset(
            repo_id,
            root=root,
            episodes=episodes,
            image_transforms=image_transforms,
            delta_timestamps=delta_timestamps,
            tolerance_s=tolerance_s,
            revision=revision,
            video_backend=video_backend,
            return_uint8=return_uint8,
            depth_output_unit=depth_output_unit,
            **lerobot_only,
        )
    return FastLeRobotDataset(repo_id, root, episodes, delta_timestamps, tolerance_s, revision, storage, meta)
