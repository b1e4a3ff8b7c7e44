"""Per-iteration metrics: a CSV row per iteration and a PNG learning curve (success rate vs env steps)."""

from __future__ import annotations

import csv
import io
import math
import os
from pathlib import Path

COLUMNS = (
    "iteration",
    "phase",
    "env_steps",
    "seed_env_steps",
    "episodes",
    "success_rate",
    "mean_return",
    "mean_chunk_reward",
    "loss_total",
    "loss_ppo",
    "loss_reg",
    "loss_value",
    "approx_kl",
    "clipfrac",
    "ratio_mean",
    "ratio_min",
    "ratio_max",
    "explained_variance",
    "return_scale",
    "planner_grad_norm",
    "critic_grad_norm",
    "critic_warmup",
    "updates",
    "reg_updates",
    "kl_stop",
    "skipped_updates",
    "target_buffer_size",
    "target_buffer_episodes",
    "eval_success_rate",
    "eval_episodes",
    "eval_return",
    "env_restarts",
    "env_steps_per_s",
)


def _fmt(value) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return "" if math.isnan(value) else f"{value:.6g}"
    return str(value)


# Columns a multi-task run also writes per task, as `<name>/<task>`.
PER_TASK = ("success_rate", "eval_success_rate", "target_buffer_size")


def per_task_metric_columns(tasks: list[str]) -> tuple[str, ...]:
    """The per-task columns of a multi-task run (none for one task: its columns are the overall ones)."""
    if len(tasks) < 2:
        return ()
    return tuple(f"{name}/{t}" for name in PER_TASK for t in tasks)


class MetricsLog:
    """Appends rows to `metrics.csv`; on resume, rows after the resumed iteration are dropped first, and a
    fresh run starts an empty file (over the rows of a run that stopped before its first checkpoint).
    `extra_columns` follow COLUMNS (a multi-task run's per-task columns)."""

    def __init__(self, path: Path, resume_iteration: int | None = None, extra_columns: tuple[str, ...] = ()):
        self.columns = (*COLUMNS, *extra_columns)
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if resume_iteration is not None and self.path.exists():
            rows = [
                r
                for r in read_metrics(self.path, complete_only=True)
                if int(r["iteration"]) <= resume_iteration
            ]
            self._write_all(rows)
        else:
            self._write_all([])

    def _write_all(self, rows: list[dict]) -> None:
        tmp = self.path.with_suffix(".csv.tmp")
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=self.columns)
            writer.writeheader()
            for row in rows:
                writer.writerow({k: row.get(k, "") for k in self.columns})
        os.replace(tmp, self.path)

    def append(self, row: dict) -> None:
        unknown = set(row) - set(self.columns)
        if unknown:
            raise KeyError(f"unknown metrics columns {sorted(unknown)}")
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, fieldnames=self.columns).writerow({k: _fmt(row.get(k)) for k in self.columns})


def read_metrics(path: Path, complete_only: bool = False) -> list[dict]:
    """The rows of a metrics.csv; `complete_only` drops a last line a killed process left unfinished."""
    text = Path(path).read_text()
    if complete_only and text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    return list(csv.DictReader(io.StringIO(text, newline="")))


def plot_learning_curve(csv_path: Path, png_path: Path, title: str = "") -> Path:
    """Success rate (training episodes and deterministic evaluation) against env steps; a multi-task run
    also gets each task's evaluation as its own line (the overall lines are then the mean over tasks)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_metrics(csv_path)
    fig, ax = plt.subplots(figsize=(6, 4))
    train = [(float(r["env_steps"]), float(r["success_rate"])) for r in rows if r["success_rate"] != ""]
    evals = [
        (float(r["env_steps"]), float(r["eval_success_rate"])) for r in rows if r["eval_success_rate"] != ""
    ]
    if train:
        ax.plot(*zip(*train), label="training rollouts (stochastic)", alpha=0.7)
    if evals:
        ax.plot(*zip(*evals), "o-", label="evaluation (deterministic DDIM)")
    prefix = "eval_success_rate/"
    for column in (c for c in (rows[0] if rows else {}) if c.startswith(prefix)):
        points = [(float(r["env_steps"]), float(r[column])) for r in rows if r.get(column, "") != ""]
        if points:
            ax.plot(*zip(*points), ".--", alpha=0.8, label=f"evaluation: {column.removeprefix(prefix)}")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize="small")
    ax.set_title(title)
    fig.tight_layout()
    tmp = Path(png_path).with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    os.replace(tmp, png_path)
    return Path(png_path)
