"""The SAC learning check's table, from curve files in the collector's layout: pooled success per setting and
a "below" verdict only beyond 2 standard errors."""

from __future__ import annotations

import argparse
import json
import subprocess
from pathlib import Path

from eval.sac_learning_check import TASKS, command, curve, keep, next_run, run_dir, table


def write_curve(out: Path, train_freq: int, task: str, seed: int, rates: dict[int, float]) -> None:
    folder = run_dir(out, "sbx", train_freq, task, seed)
    folder.mkdir(parents=True)
    points = [
        {"env_steps": s, "success_rate": r, "avg_return": 0.0, "episodes": 20} for s, r in rates.items()
    ]
    (folder / f"{task}_curve.json").write_text(json.dumps({"task": task, "points": points}))


def test_table_verdicts_and_pending_cells(tmp_path):
    args = argparse.Namespace(
        output_dir=tmp_path / "unused",
        results_dir=tmp_path,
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


def test_utd_1_and_the_cheapest_ratio_run_first_and_the_ratio_between_only_where_the_cheapest_is_below(
    tmp_path,
):
    args = argparse.Namespace(
        results_dir=tmp_path, backend="sbx", eval_episodes=20, seeds=[0, 1], report_steps=[100_000, 200_000]
    )
    assert next_run(args) == (1, TASKS[0], 0)
    write_curve(tmp_path, 1, TASKS[0], 0, {100_000: 0.9, 200_000: 0.9})
    assert next_run(args) == (4, TASKS[0], 0)
    for task in TASKS:
        for seed in (0, 1):
            for f in (1, 4):
                if curve(tmp_path, "sbx", f, task, seed) is None:
                    low = task == TASKS[1] and f == 4
                    write_curve(tmp_path, f, task, seed, {100_000: 0.2 if low else 0.9, 200_000: 0.9})
    # the cheapest is below UTD 1 on the second task only: train_freq 2 runs there, nowhere else
    assert next_run(args) == (2, TASKS[1], 0)
    write_curve(tmp_path, 2, TASKS[1], 0, {100_000: 0.9, 200_000: 0.9})
    assert next_run(args) == (2, TASKS[1], 1)
    write_curve(tmp_path, 2, TASKS[1], 1, {100_000: 0.9, 200_000: 0.9})
    assert next_run(args) is None
    rows = [line for line in table(args).splitlines() if line.startswith("| ")]
    assert f"| {TASKS[0]} | 100,000 | 90 | not needed | 90 (not below) |" in rows
    assert f"| {TASKS[1]} | 100,000 | 90 | 90 (not below) | 20 (below) |" in rows


def test_a_finished_run_is_kept_in_the_results_folder_and_committed(tmp_path):
    """The compact results leave the (ignored) output folder for the repository, committed at once, so a fresh
    clone sees the run as finished; the buffer and checkpoints stay behind."""
    repo = tmp_path / "repo"
    subprocess.run(["git", "init", "-q", str(repo)], check=True)
    for key, value in (("user.email", "t@t"), ("user.name", "t")):
        subprocess.run(["git", "-C", str(repo), "config", key, value], check=True)
    args = argparse.Namespace(
        output_dir=tmp_path / "outputs", results_dir=repo / "results", backend="sbx", commit=True
    )
    task = TASKS[1]
    write_curve(args.output_dir, 2, task, 1, {25_000: 0.4})
    source = run_dir(args.output_dir, "sbx", 2, task, 1)
    (source / f"{task}_sac.json").write_text(json.dumps({"backend": "sbx", "train_freq": 2}))
    (source / f"{task}.npz").write_bytes(b"a large buffer")
    assert curve(args.results_dir, "sbx", 2, task, 1) is None
    target = keep(args, 2, task, 1)
    assert sorted(p.name for p in target.iterdir()) == [f"{task}_curve.json", f"{task}_sac.json"]
    assert curve(args.results_dir, "sbx", 2, task, 1) == {25_000: 0.4}
    tracked = subprocess.run(
        ["git", "-C", str(repo), "ls-files"], capture_output=True, text=True, check=True
    ).stdout.split()
    folder = f"results/sbx_tf2/{task}_seed1"
    assert tracked == [f"{folder}/{task}_curve.json", f"{folder}/{task}_sac.json"]
    log = subprocess.run(["git", "-C", str(repo), "log", "--format=%s"], capture_output=True, text=True)
    assert log.stdout.strip() == f"SAC learning check: sbx train_freq 2, {task} seed 1"
