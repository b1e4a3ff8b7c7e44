"""A SAC replay buffer's statistics: episodes, transitions and the share of episodes that reach success, of
the whole buffer and of each data selection. The report's data tables show them; a SAC step writes them
beside its buffer when it finishes (`buffer_stats.json`, which the ledger keeps: the buffer is too large)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from eval.reproduce_lib.presets import MAIN_SELECT, NEAR_OPTIMAL

# Relative to a SAC step's folder; the ledger keeps it.
BUFFER_STATS = "out/buffer_stats.json"


def buffer_stats(path: Path, select: str) -> dict | None:
    """Episodes, transitions and episode success share of one SAC buffer under a --select (None: no
    buffer)."""
    from lerobot_sodp.data.sources.select import select_episodes

    if not path.exists():
        return None
    with np.load(path) as z:
        dones, success = z["dones"].astype(bool), z["success"].astype(bool)
    ends = np.flatnonzero(dones) + 1
    if len(ends) == 0 or ends[-1] < len(dones) - 1:
        ends = np.append(ends, len(dones))
    starts = np.concatenate(([0], ends[:-1]))
    lengths = (ends - starts).tolist()
    idx = select_episodes(lengths, select)
    wins = [bool(success[starts[i] : ends[i]].any()) for i in idx]
    return {
        "episodes": len(idx),
        "transitions": int(sum(lengths[i] for i in idx)),
        "success_share": 100.0 * float(np.mean(wins)) if wins else float("nan"),
    }


def halves_stats(buffer: Path) -> dict[str, dict | None]:
    """buffer_stats of the whole buffer, its first (pre-training) and its last (near-optimal) half."""
    return {sel: buffer_stats(buffer, sel) for sel in ("all", MAIN_SELECT, NEAR_OPTIMAL)}


def write_buffer_stats(buffer: Path) -> None:
    """halves_stats of `buffer`, written beside it for the report once the buffer itself (not committed) is
    gone."""
    (buffer.parent / Path(BUFFER_STATS).name).write_text(json.dumps(halves_stats(buffer), indent=1) + "\n")


def kept_or_read(buffer: Path) -> dict[str, dict | None]:
    """halves_stats of `buffer`, from the stats its SAC step wrote when the buffer is gone."""
    kept = buffer.parent / Path(BUFFER_STATS).name
    return json.loads(kept.read_text()) if not buffer.exists() and kept.exists() else halves_stats(buffer)
