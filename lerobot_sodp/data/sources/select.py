"""`--select=all|first:F|last:F|first_episodes:N`: which whole episodes of one task's buffer to keep.

SODP pre-trains on the *first 50%* of each task's SAC replay buffer (early, poor behaviour). The cut is made
on whole episodes: from the start (or the end) of the buffer, episodes are taken while their transitions
add up to at most floor(F * transitions of that task), and at least one episode is always kept.
`first_episodes:N` keeps the first N episodes of each task (all of a task that has fewer): the MTDiff
release's sub-optimal split is its first 1000 episodes of 2000 per task.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

USAGE = "--select must be 'all', 'first:F' or 'last:F' (0 < F <= 1) or 'first_episodes:N' (N >= 1)"


@dataclass(frozen=True)
class Selection:
    mode: str  # "all" | "first" | "last" | "first_episodes"
    fraction: float = 1.0
    count: int = 0  # first_episodes only

    def __str__(self) -> str:
        if self.mode == "first_episodes":
            return f"first_episodes:{self.count}"
        return "all" if self.mode == "all" else f"{self.mode}:{self.fraction:g}"


def parse_selection(spec: str) -> Selection:
    """Parse 'all', 'first:F' or 'last:F' with 0 < F <= 1, or 'first_episodes:N' with N >= 1."""
    text = spec.strip().lower()
    if text == "all":
        return Selection("all")
    mode, sep, frac = text.partition(":")
    if sep and mode == "first_episodes":
        if not frac.isdigit() or int(frac) < 1:
            raise ValueError(f"{USAGE}; got {spec!r}")
        return Selection(mode, count=int(frac))
    if not sep or mode not in ("first", "last"):
        raise ValueError(f"{USAGE}; got {spec!r}")
    try:
        fraction = float(frac)
    except ValueError as err:
        raise ValueError(f"--select fraction must be a number in (0, 1], got {frac!r} in {spec!r}") from err
    if not 0.0 < fraction <= 1.0 or math.isnan(fraction):
        raise ValueError(f"--select fraction must be in (0, 1], got {fraction} in {spec!r}")
    return Selection(mode, fraction)


def select_episodes(lengths: Sequence[int], selection: Selection | str) -> list[int]:
    """Indices (in buffer order) of the episodes `selection` keeps, given each episode's transition count."""
    if isinstance(selection, str):
        selection = parse_selection(selection)
    n = len(lengths)
    if n == 0:
        return []
    if selection.mode == "all":
        return list(range(n))
    if selection.mode == "first_episodes":
        return list(range(min(selection.count, n)))
    budget = math.floor(selection.fraction * sum(lengths) + 1e-9)
    order = range(n) if selection.mode == "first" else range(n - 1, -1, -1)
    kept: list[int] = []
    used = 0
    for i in order:
        if used + lengths[i] > budget and kept:
            break
        if used + lengths[i] > budget:  # the first episode alone exceeds the budget: keep it anyway
            kept.append(i)
            break
        kept.append(i)
        used += lengths[i]
    return sorted(kept)
