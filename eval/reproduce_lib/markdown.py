"""The report's markdown pieces and number formats: every table of report.md (and of the fine-tune sweep's
report) formats its cells here, so a number reads the same everywhere."""

from __future__ import annotations

import numpy as np

from eval.reproduce_lib.verdicts import Numbers, mean_std


def fmt_cell(values: list[float] | None) -> str:
    """Mean ± sample std over seeds ("-": no values; the mean alone for one)."""
    if not values:
        return "-"
    m, s = mean_std(values)
    return f"{m:.1f}" if s is None else f"{m:.1f} ± {s:.1f}"


def md_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def mean_over_tasks(numbers: Numbers, tasks) -> str:
    """The mean over `tasks` of each task's mean over seeds; "-" unless every task has a number."""
    means = [mean_std(numbers[t])[0] for t in tasks if numbers.get(t)]
    return f"{np.mean(means):.1f}" if len(means) == len(tasks) and means else "-"


def minutes(wall_s: float | None) -> str:
    """Wall minutes of a run, "-" when there is no (or a zero) wall time."""
    return f"{wall_s / 60:.1f}" if wall_s else "-"


def percent(value: float | None) -> str:
    return f"{value:.1f}" if value is not None else "-"
