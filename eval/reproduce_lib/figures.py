"""Success-rate figures (the report's learning curves, the fine-tune sweep's): one look for all of them,
drawn headless (matplotlib's Agg backend: no display on a compute node)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import numpy as np


@contextlib.contextmanager
def success_figure(
    path: Path,
    title: str,
    xlabel: str,
    *,
    size: tuple[float, float] = (6.5, 4.2),
    ylabel: str = "success rate (%)",
    legend: dict | None = None,
) -> Iterator:
    """Axes of success (%) against `xlabel`, saved to `path` (100 dpi) when the body has drawn on them;
    `legend`: the legend's keyword arguments."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=size)
    try:
        yield ax
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.set_ylim(-2, 102)
        ax.grid(alpha=0.3)
        ax.legend(**(legend or {"fontsize": 8, "loc": "best"}))
        ax.set_title(title)
        fig.tight_layout()
        fig.savefig(path, dpi=100)
    finally:
        plt.close(fig)


def mean_with_band(ax, xs: np.ndarray, ys: np.ndarray, label: str):
    """The mean over seeds (the rows of `ys`) as a line, and their min-max band when there are several;
    returns the line."""
    line = ax.plot(xs, ys.mean(0), "o-", label=label)[0]
    if len(ys) > 1:
        ax.fill_between(xs, ys.min(0), ys.max(0), color=line.get_color(), alpha=0.15)
    return line


def aligned(curves: list[list[tuple[float, float]]]) -> tuple[np.ndarray, np.ndarray]:
    """Curves of (x, y) points cut to the shortest: (the mean x per point, y per curve and point)."""
    n = min(len(c) for c in curves)
    xs = np.mean([[x for x, _ in c[:n]] for c in curves], axis=0)
    return xs, np.array([[y for _, y in c[:n]] for c in curves])
