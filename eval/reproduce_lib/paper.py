"""The paper's numbers that a report prints beside ours (docs/method.md, "4. The paper's numbers we compare
against"), in % success. The paper's MT10 is its own choice of ten tasks: only the six it shares with
Meta-World's MT10 have a per-task number here, and its means are over its own ten."""

from __future__ import annotations

# SODP fine-tuned from sub-optimal pre-training, per task of the paper's MT10 set (Meta-World v2 names).
SODP_MT10_PER_TASK = {
    "basketball": 52.67,
    "button-press": 88.00,
    "dial-turn": 80.67,
    "drawer-close": 100.00,
    "peg-insert-side": 62.67,
    "pick-place": 36.67,
    "push": 33.33,
    "reach": 68.67,
    "sweep-into": 60.67,
    "window-open": 69.33,
}
# Means over the paper's MT10 set: main-table method -> its mean (the methods the paper scores on MT10).
MT10_MEANS = {"bc": 65.27, "sac": 60.01}
# What the paper says about each ordering we check (verdicts.CLAIMS), where it says something.
CLAIMS = {
    "bc > none": "the paper: fine-tuning without a regulariser (as DPPO) fails in the multi-task setting",
    "SODP (bc) > BC-only": (
        "the paper: BC-only 51.3 / 21.3 / 26.7 vs SODP 60.7 / 41.2 / 50.5 on button-press-topdown / "
        "basketball / stick-pull"
    ),
    "SODP (bc) > SAC from scratch": "the paper: 65.27 vs single-task SAC 60.01 on its MT10 set",
}


def paper_task(task: str) -> str:
    """Our task name in the paper's naming (Meta-World v3 ids drop their version suffix)."""
    return task.rsplit("-v", 1)[0]


def sodp_mt10_row(tasks: list[str]) -> dict[str, float]:
    """The paper's per-task SODP number for each of `tasks` it reports."""
    return {t: SODP_MT10_PER_TASK[paper_task(t)] for t in tasks if paper_task(t) in SODP_MT10_PER_TASK}
