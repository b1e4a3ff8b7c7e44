"""Reading the finished steps' outputs (eval_info.json, metrics.csv, done.json) into plain numbers: what the
tables collect from. A step that did not finish gives None, or is left out of the numbers."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from eval.reproduce_lib.plan import Plan
from eval.reproduce_lib.steps import read_done
from eval.reproduce_lib.verdicts import Numbers
from lerobot_sodp.finetune.metrics import read_metrics


def eval_curve(rows: list[dict]) -> list[tuple[float, float]]:
    """(env steps, deterministic eval success in %) of a fine-tune run's metrics.csv rows."""
    return [
        (float(r["env_steps"]), 100.0 * float(r["eval_success_rate"])) for r in rows if r["eval_success_rate"]
    ]


def wall(plan: Plan, name: str) -> float | None:
    """Wall seconds of a finished step (None: not finished)."""
    done = read_done(plan.work, name)
    return done["wall_s"] if done else None


def metrics_csv(plan: Plan, name: str) -> Path | None:
    """The metrics.csv of a finished fine-tune run (None: not finished)."""
    path = plan.out(name) / "metrics.csv"
    return path if read_done(plan.work, name) and path.exists() else None


def run_curve(plan: Plan, name: str) -> list[tuple[float, float]] | None:
    """eval_curve of a finished fine-tune run (None: not finished)."""
    path = metrics_csv(plan, name)
    return eval_curve(read_metrics(path)) if path is not None else None


def last_metrics_row(plan: Plan, name: str) -> dict | None:
    """The last metrics.csv row of a finished fine-tune run (None: not finished, or no row yet)."""
    path = metrics_csv(plan, name)
    rows = read_metrics(path) if path else []
    return rows[-1] if rows else None


def regulariser_updates(plan: Plan, name: str) -> int | None:
    """Minibatch steps of a finished fine-tune run that applied its regulariser (None: not finished)."""
    path = metrics_csv(plan, name)
    if path is None:
        return None
    return sum(int(r.get("reg_updates") or 0) for r in read_metrics(path) if r["phase"] == "train")


def finetune_numbers(plan: Plan, **meta) -> Numbers:
    """task -> lerobot-eval success of each seed's fine-tuned checkpoint matching `meta`. A BC-only run
    whose regulariser never applied (empty target buffer: no success to imitate) trained nothing: it is a
    no-op, not a number, and is left out (the main table's `no_op_tasks`)."""
    out: Numbers = {}
    for s in plan.find(kind="finetune", **meta):
        if s.meta["variant"] == "bc_only" and regulariser_updates(plan, s.name) == 0:
            continue
        value = plan.success(s.name, s.meta["task"])
        if value is not None:
            out.setdefault(s.meta["task"], []).append(value)
    return out


def mean(values: list[float]) -> float | None:
    """The mean, None for no values."""
    return float(np.mean(values)) if values else None
