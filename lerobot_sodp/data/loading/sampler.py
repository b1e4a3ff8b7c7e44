"""LeRobot's EpisodeAwareSampler with its frame indices computed a chunk at a time.

`EpisodeAwareSampler` maps each shuffled position to a frame with a `searchsorted` and a few int conversions
per index, a few microseconds each: about a millisecond per batch of 256, in the training process, which is
as long as the planner's whole update on a GPU. This subclass yields the same indices in the same order
(the same `(seed, epoch)` permutation, the same position -> frame map, the same `state_dict`), vectorised.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch
from lerobot.datasets.sampler import EpisodeAwareSampler

from lerobot_sodp.data.loading.dataset import EpisodeRowMap

CHUNK = 8192


class FastEpisodeAwareSampler(EpisodeAwareSampler):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._before = np.concatenate(([0], self._cum_lengths[:-1]))

    def _frame_indices(self, positions: np.ndarray) -> np.ndarray:
        episode = np.searchsorted(self._cum_lengths, positions, side="right")
        absolute = self._starts[episode] + (positions - self._before[episode])
        mapping = self._absolute_to_relative
        if mapping is None:
            return absolute
        if isinstance(mapping, EpisodeRowMap):
            return mapping.rows(absolute)
        return np.fromiter((mapping[a] for a in absolute.tolist()), dtype=np.int64, count=len(absolute))

    def _iter_epoch(self, epoch: int, start: int) -> Iterator[int]:
        order = None
        if self.shuffle:
            order = torch.randperm(self._num_frames, generator=self._epoch_generator(epoch)).numpy()
        for lo in range(start, self._num_frames, CHUNK):
            hi = min(lo + CHUNK, self._num_frames)
            positions = order[lo:hi] if order is not None else np.arange(lo, hi, dtype=np.int64)
            yield from self._frame_indices(positions).tolist()
