"""The pre-training loss curve from lerobot-train's log lines, and the rule that calls it flattened.

lerobot-train logs `step:<n> ... loss:<x>` every `--log_freq` steps (the plan sets a tenth of the steps),
`n` abbreviated (`2K`, `1.2M`). Flattened means: the mean loss of the last fifth of the logged points is
within `tolerance` (relative) of the mean of the fifth before it, so more steps at this learning-rate
schedule would barely lower it.
"""

from __future__ import annotations

import re
from pathlib import Path

from eval.reproduce_lib.ledger import LOG_TAIL

LINE = re.compile(r"\bstep:(?P<step>[\d.]+)(?P<unit>[KMB]?)\b.*?\bloss:(?P<loss>[-\d.e+]+)")
UNITS = {"": 1, "K": 1_000, "M": 1_000_000, "B": 1_000_000_000}
FLAT_TOLERANCE = 0.03


def loss_curve(text: str) -> list[tuple[int, float]]:
    """(step, loss) of every training log line in `text`, in order."""
    return [
        (round(float(m["step"]) * UNITS[m["unit"]]), float(m["loss"]))
        for m in (LINE.search(line) for line in text.splitlines())
        if m
    ]


def flattening(curve: list[tuple[int, float]], tolerance: float = FLAT_TOLERANCE) -> dict | None:
    """The last fifth's mean loss relative to the fifth before it, and whether that is within `tolerance`
    (None: fewer than 10 points, too few to tell)."""
    if len(curve) < 10:
        return None
    k = len(curve) // 5
    last = sum(loss for _, loss in curve[-k:]) / k
    before = sum(loss for _, loss in curve[-2 * k : -k]) / k
    change = (last - before) / before
    return {"change": change, "flattened": abs(change) <= tolerance, "tolerance": tolerance}


def step_log(folder: Path) -> str:
    """A finished step's log: the whole of it in its work folder, else the ledger's kept tail."""
    for name in ("log.txt", LOG_TAIL):
        if (folder / name).exists():
            return (folder / name).read_text(errors="replace")
    return ""
