"""Per-episode feature stats equal to LeRobot's `compute_episode_stats`, with fewer numpy calls.

LeRobot's stats (min, max, mean, std, count and histogram quantiles q01..q99 over 5000 bins per dimension)
dominate the fast writer's time. For one episode LeRobot's `RunningQuantileStats` sees a single batch, so
its result is numpy's min/max/mean of the batch plus quantiles interpolated in a histogram whose cumulative
counts are the `searchsorted` positions of the bin edges in the sorted column (exactly what `np.histogram`
computes for explicit edges). This does the same arithmetic with one sort per feature and one cumulative
sum per dimension; `tests/test_writer.py` checks the values equal LeRobot's function. Non-image only.
"""

from __future__ import annotations

import numpy as np
from lerobot.datasets.compute_stats import DEFAULT_QUANTILES, _reshape_stats_by_axis

NUM_BINS = 5000  # RunningQuantileStats' default num_quantile_bins
_Q_KEYS = [f"q{int(q * 100):02d}" for q in DEFAULT_QUANTILES]


def feature_stats(array: np.ndarray) -> dict[str, np.ndarray]:
    """Stats of one non-image feature of one episode, array (T, *shape) with T >= 2."""
    original_shape = array.shape
    batch = array.reshape(-1, 1) if array.ndim == 1 else array
    batch = batch.reshape(-1, batch.shape[-1])
    batch = batch.astype(np.result_type(batch.dtype, np.float32), copy=False)
    count, dims = batch.shape

    mean = np.mean(batch, axis=0)
    vmin, vmax = np.min(batch, axis=0), np.max(batch, axis=0)
    variance = np.mean(batch**2, axis=0) - mean**2
    stats = {
        "min": vmin.copy(),
        "max": vmax.copy(),
        "mean": mean.copy(),
        "std": np.sqrt(np.maximum(0, variance)),
        "count": np.array([original_shape[0]]),
    }

    edges = np.stack([np.linspace(vmin[i] - 1e-10, vmax[i] + 1e-10, NUM_BINS + 1) for i in range(dims)])
    ordered = np.sort(batch, axis=0)
    cum = np.empty((dims, NUM_BINS + 1))
    for i in range(dims):
        col = ordered[:, i]
        cum[i, :-1] = col.searchsorted(edges[i, :-1], "left")
        cum[i, -1] = col.searchsorted(edges[i, -1:], "right")[0]
    cumsum = np.cumsum(np.diff(cum, axis=1), axis=1)  # LeRobot's np.cumsum(histogram)

    targets = np.asarray(DEFAULT_QUANTILES) * count
    idx = np.stack([row.searchsorted(targets) for row in cumsum])  # (D, Q)
    rows = np.arange(dims)[:, None]
    inner = np.clip(idx, 1, NUM_BINS - 1)
    count_before = cumsum[rows, inner - 1]
    count_in_bin = cumsum[rows, inner] - count_before
    left = edges[rows, inner]
    with np.errstate(divide="ignore", invalid="ignore"):  # empty bins give inf/nan, replaced by `left`
        fraction = (targets[None, :] - count_before) / count_in_bin
        values = np.where(count_in_bin == 0, left, left + fraction * (edges[rows, inner + 1] - left))
    values = np.where(idx == 0, edges[:, :1], values)
    values = np.where(idx >= NUM_BINS, edges[:, -1:], values)
    for q, key in enumerate(_Q_KEYS):
        stats[key] = values[:, q].copy()
    return _reshape_stats_by_axis(stats, 0, array.ndim == 1, original_shape)


def episode_stats(
    episode: dict[str, np.ndarray], features: dict[str, dict]
) -> dict[str, dict[str, np.ndarray]]:
    """`compute_episode_stats(episode, features)` for non-image features (strings are skipped, as there)."""
    out = {}
    for key, data in episode.items():
        dtype = features[key]["dtype"]
        if dtype in ("string", "language"):
            continue
        if dtype in ("image", "video"):
            raise NotImplementedError(f"fast stats do not handle {dtype} feature {key!r}")
        out[key] = feature_stats(np.asarray(data))
    return out
