"""Collecting: the finished steps' outputs read into one plain, JSON-able dict, written as `results.json`.

Reading the steps' files is the tables' `collect` (through `outputs.py`) and this module's; the dict holds
everything report.md shows, so the report can be rendered again, and tested, from results.json alone (a
fresh clone has no work folder: it is git-ignored). A number whose step did not finish is missing (None, or
left out of its table), and reads "-" in the report.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import platform
from pathlib import Path

from eval.reproduce_lib.ledger import size_bytes
from eval.reproduce_lib.outputs import metrics_csv, wall
from eval.reproduce_lib.plan import Plan
from eval.reproduce_lib.presets import MAIN_SELECT, NEAR_OPTIMAL
from eval.reproduce_lib.steps import read_done
from eval.reproduce_lib.tables import EXTRA_TABLES, MAIN
from eval.reproduce_lib.tables.adroit import ADROIT_CONFIG, ADROIT_SELECT
from eval.runs import REPO_ROOT

RESULTS = "results.json"
# 2: results.json holds everything the report shows (1, unnumbered: the main table, verdicts and extra data)
VERSION = 3  # 3: no_op cells are [no-op runs, finished runs]
STAGES = ("sac", "data", "pretrain", "finetune", "finetune_multi", "eval")


def collect_results(plan: Plan, status: dict[str, str], elapsed_s: float) -> dict:
    """Everything report.md shows, read from the finished steps of `plan`; `status` is each step's state in
    this invocation and `elapsed_s` its wall time. The main table's entry is at the top level, each other
    table's under `extra`."""
    return {
        "version": VERSION,
        "preset": plan.preset.name,
        "tables": list(plan.tables),
        "generated": datetime.datetime.now(datetime.UTC).isoformat(timespec="minutes"),
        "machine": machine(),
        "elapsed_s": elapsed_s,
        "settings": _settings(plan),
        **MAIN.collect(plan),
        "extra": {t.name: t.collect(plan) for t in EXTRA_TABLES if t.name in plan.tables},
        "metrics_csv": metrics_to_copy(plan),
        "stages": _stages(plan),
        "work": _shown(plan.work),
        "status": status,
        "wall_s": {n: wall(plan, n) for n in plan.steps},
        "ledger": _ledger(plan),
    }


def machine() -> str:
    import torch

    cpu = platform.processor() or platform.machine()
    return (
        f"{platform.platform()}, {cpu}, {os.cpu_count()} CPU cores, Python {platform.python_version()}, "
        f"torch {torch.__version__}"
        + (f", GPU {torch.cuda.get_device_name(0)}" if torch.cuda.is_available() else "")
    )


def _shown(path: Path) -> str:
    """A path relative to the repository when it is inside it (the report is committed)."""
    try:
        return str(Path(path).resolve().relative_to(REPO_ROOT))
    except ValueError:
        return str(path)


def _settings(plan: Plan) -> dict:
    """The preset's values (and the fixed data selections) the report's text quotes."""
    p = plan.preset
    return {
        **dataclasses.asdict(p),
        "ft_env_steps": p.ft_env_steps,
        "baseline_sac_steps": p.baseline_sac_steps,
        "baseline_seeds": list(p.baseline_seeds),
        "lambda_on": p.lambda_on,
        "main_select": MAIN_SELECT,
        "near_optimal": NEAR_OPTIMAL,
        "adroit_select": ADROIT_SELECT,
        "adroit_config": ADROIT_CONFIG,
        # every fine-tune env step counts in the budget, seeding included (the cost table says so)
        "seeding_in_budget": True,
    }


def _stages(plan: Plan) -> list[dict]:
    """Steps, finished steps and the sum of their wall seconds per stage of the pipeline."""
    rows = []
    for kind in STAGES:
        ss = plan.find(kind=kind)
        finished = sum(1 for s in ss if read_done(plan.work, s.name))
        wall_s = sum(wall(plan, s.name) or 0 for s in ss)
        rows.append({"kind": kind, "steps": len(ss), "finished": finished, "wall_s": wall_s})
    return rows


def metrics_to_copy(plan: Plan) -> list[str]:
    """Fine-tune steps (single- and multi-task) whose metrics.csv is copied beside the report."""
    runs = [*plan.find(kind="finetune"), *plan.find(kind="finetune_multi")]
    return [s.name for s in runs if metrics_csv(plan, s.name) is not None]


def _ledger(plan: Plan) -> dict | None:
    """Entries and size of the committed ledger beside the work folder (None: no ledger)."""
    root = plan.work.parent / "steps"
    if not root.is_dir():
        return None
    entries = sum(1 for s in plan.steps if (root / s / "done.json").exists())
    return {"path": _shown(root), "entries": entries, "mb": size_bytes(root) / 1e6}


def write_results(results: dict, results_dir: Path) -> Path:
    path = Path(results_dir) / RESULTS
    path.write_text(json.dumps(results, indent=2) + "\n")
    return path


def read_results(results_dir: Path) -> dict:
    """results.json of `results_dir`; refuses one written before it held the whole report."""
    path = Path(results_dir) / RESULTS
    results = json.loads(path.read_text())
    if results.get("version") != VERSION:
        raise ValueError(
            f"{path} is version {results.get('version', 1)}, not {VERSION}: it does not hold the whole "
            "report; rebuild it from the finished steps (their work folder) with --report_only"
        )
    return results
