"""The paper's orderings as verdicts: pure functions of success numbers, shared by the report and the sweep.

Kept apart from reading and rendering so they are tested on hand-made numbers (tests/test_reproduce.py) and
their texts can be stored in results.json as they were judged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# The paper's orderings (docs/method.md §4): (claim, better method, worse method)
CLAIMS = (
    ("bc > kl", "bc", "kl"),
    ("bc > pretrain", "bc", "pretrain"),
    ("bc > none", "bc", "none"),
    ("SODP (bc) > BC-only", "bc", "bc_only"),
    ("multi-task > single-task pre-training (before fine-tuning)", "pretrained_multi", "pretrained_single"),
    ("multi-task > single-task pre-training (after SODP fine-tuning)", "bc", "single_bc"),
    ("SODP (bc) > SAC from scratch", "bc", "sac"),
)

Numbers = dict[str, list[float]]  # task -> values (one per seed), in percent
HOLDS, WITHIN_NOISE, FAILS = "holds beyond 2 SE", "within noise", "fails beyond 2 SE"


def mean_std(values: list[float]) -> tuple[float, float | None]:
    """Mean and sample std (ddof=1; None for a single value)."""
    arr = np.asarray(values, dtype=float)
    return float(arr.mean()), (float(arr.std(ddof=1)) if len(arr) > 1 else None)


def _se_of_mean(values: list[float], n_episodes: int) -> float:
    """Standard error (points) of a task's mean success: the larger of the seed spread's and the binomial one
    over all evaluation episodes, the latter with (successes + 1) / (episodes + 2) so that 0% and 100% still
    carry the uncertainty of a finite evaluation."""
    m, s = mean_std(values)
    n = max(n_episodes, 1) * len(values)
    p = (m / 100.0 * n + 1) / (n + 2)
    binomial = 100.0 * math.sqrt(p * (1 - p) / n)
    return binomial if s is None else max(s / math.sqrt(len(values)), binomial)


@dataclass
class Verdict:
    claim: str
    holds: bool | None  # None = not measured
    text: str
    diff: float | None = None
    within_noise: bool | None = None
    failing_tasks: tuple[str, ...] = ()
    tasks: tuple[str, ...] = ()  # the tasks both sides have (the mean is over these)
    two_se: float | None = None  # 2 standard errors of the difference, in points

    @property
    def outcome(self) -> str | None:
        return outcome(self.to_json())

    def to_json(self) -> dict:
        """The verdict as results.json keeps it, its text included (the report shows the text)."""
        return {
            "claim": self.claim,
            "holds": self.holds,
            "diff": self.diff,
            "within_noise": self.within_noise,
            "failing_tasks": list(self.failing_tasks),
            "text": self.text,
        }


def outcome(verdict: dict) -> str | None:
    """One of three words for a verdict as results.json keeps it (None = not measured): an ordering holds or
    fails only beyond 2 standard errors; a smaller difference either way is within noise, not a win."""
    if verdict["holds"] is None:
        return None
    if verdict["within_noise"]:
        return WITHIN_NOISE
    return HOLDS if verdict["holds"] else FAILS


def compare(claim: str, better: Numbers | None, worse: Numbers | None, n_episodes: int) -> Verdict:
    """Does `better` beat `worse` on the mean over the tasks both have? Per task too, with a noise check:
    the difference counts as within noise when it is at most 2 standard errors (see _se_of_mean). A tie
    does not hold."""
    tasks = [t for t in (better or {}) if (worse or {}).get(t) and better.get(t)]
    if not tasks:
        return Verdict(claim, None, f"**{claim}: not measured** (no runs for both sides).")
    a = [mean_std(better[t])[0] for t in tasks]
    b = [mean_std(worse[t])[0] for t in tasks]
    diff = float(np.mean(a) - np.mean(b))
    se = math.sqrt(
        sum(_se_of_mean(better[t], n_episodes) ** 2 + _se_of_mean(worse[t], n_episodes) ** 2 for t in tasks)
    ) / len(tasks)
    noisy = abs(diff) <= 2 * se
    holds = diff > 0
    failing = tuple(t for t, x, y in zip(tasks, a, b) if not x > y)
    per_task = "; ".join(
        f"{t}: {x:.1f} vs {y:.1f} ({'holds' if x > y else 'does not hold'})" for t, x, y in zip(tasks, a, b)
    )
    verdict = WITHIN_NOISE if noisy else (HOLDS if holds else FAILS)
    tie = " (a tie)" if diff == 0 else ""
    where = f" Not ahead on {', '.join(failing)}." if failing and holds else ""
    text = (
        f"**{claim}: {verdict}**{tie} on the mean over {len(tasks)} task(s): {np.mean(a):.1f}% vs "
        f"{np.mean(b):.1f}% ({diff:+.1f} points; 2 standard errors = {2 * se:.1f} points).{where} "
        f"Per task: {per_task}."
    )
    return Verdict(claim, holds, text, diff, noisy, failing, tuple(tasks), 2 * se)


def ordering_verdicts(main: dict[str, Numbers], n_episodes: int) -> list[Verdict]:
    """The paper's orderings checked on the main table's numbers (method -> task -> values in %)."""
    return [compare(claim, main.get(a), main.get(b), n_episodes) for claim, a, b in CLAIMS]
