"""The SAC learning check's table, from curve files in the collector's layout: pooled success per setting and
a "below" verdict only beyond 2 standard errors."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from eval.sac_learning_check import TASKS, command, run_dir, table


def write_curve(out: Path, train_freq: int, task: str, seed: int, rates: dict[int, float]) -> None:
    folder = run_dir(out, "sbx", train_freq, task, seed)
    folder.mkdir(parents=True)
    points = [
        {"env_steps": s, "success_rate": r, "avg_return": 0.0, "episodes": 20} for s, r in rates.items()
    ]
    (folder / f"{task}_curve.json").write_text(json.dumps({"task": task, "points": points}))


def test_table_verdicts_and_pending_cells(tmp_path):
    args = argparse.Namespace(
        output_dir=tmp_path,
        backend="sbx",
        steps=200_000,
        eval_every=25_000,
        eval_episodes=20,
        seeds=[0, 1],
        report_steps=[100_000, 200_000],
    )
    task = TASKS[0]
    for seed in (0, 1):
        write_curve(tmp_path, 1, task, seed, {100_000: 0.9, 200_000: 0.9})
        write_curve(tmp_path, 2, task, seed, {100_000: 0.85, 200_000: 0.9})  # 5 points lower: noise
        write_curve(tmp_path, 4, task, seed, {100_000: 0.3, 200_000: 0.9})  # 60 points lower: below
    rows = {line.split(" | ")[1]: line for line in table(args).splitlines() if line.startswith(f"| {task}")}
    assert rows["100,000"] == f"| {task} | 100,000 | 90 | 85 (not below) | 30 (below) |"
    assert rows["200,000"] == f"| {task} | 200,000 | 90 | 90 (not below) | 90 (not below) |"
    assert f"| {TASKS[1]} | 100,000 | pending | pending | pending |" in table(args)
    cmd = command(args, 4, task, 1)
    assert "--sac.train_freq=4" in cmd and "--resume=true" in cmd and "--sac.eval_every=25000" in cmd
