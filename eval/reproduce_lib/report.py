"""`report.md` and the files beside it, in three parts: collect, render, draw and copy.

`results.collect_results` reads the finished steps' outputs into the dict written as results.json,
`render.render_report` turns the dict into report.md's text, the tables' `figures` draw the PNGs it links
to from that dict, and each fine-tune run's metrics.csv is copied beside it. `rewrite_report` redoes the
rendering and drawing from results.json alone, for a results folder whose work folder is gone.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from eval.reproduce_lib.plan import Plan
from eval.reproduce_lib.render import render_report
from eval.reproduce_lib.results import collect_results, read_results, write_results
from eval.reproduce_lib.tables import EXTRA_TABLES, MAIN

REPORT = "report.md"


def write_report(plan: Plan, results_dir: Path, status: dict[str, str], elapsed_s: float) -> Path:
    """Write report.md, results.json, metrics/*.csv and learning_curve_*.png into `results_dir`."""
    results_dir.mkdir(parents=True, exist_ok=True)
    results = collect_results(plan, status, elapsed_s)
    write_results(results, results_dir)
    copy_metrics(plan, results["metrics_csv"], results_dir)
    return _render(results, results_dir)


def rewrite_report(results_dir: Path) -> Path:
    """report.md and learning_curve_*.png again from `results_dir`'s results.json, nothing else."""
    return _render(read_results(results_dir), results_dir)


def _render(results: dict, results_dir: Path) -> Path:
    MAIN.figures(results, results_dir)
    for table in EXTRA_TABLES:
        if table.name in results["extra"]:
            table.figures(results["extra"][table.name], results_dir)
    report = results_dir / REPORT
    report.write_text(render_report(results))
    return report


def copy_metrics(plan: Plan, names: list[str], out_dir: Path) -> list[Path]:
    """metrics/<step>.csv for each named fine-tune step (`results.metrics_to_copy`); CSVs of runs that are
    not in this report (an earlier run's) are removed, so the folder matches the report."""
    metrics_dir = Path(out_dir) / "metrics"
    if names:
        metrics_dir.mkdir(exist_ok=True)
    for stale in sorted(metrics_dir.glob("*.csv")) if metrics_dir.exists() else []:
        if stale.stem not in names:
            stale.unlink()
    return [Path(shutil.copyfile(plan.out(n) / "metrics.csv", metrics_dir / f"{n}.csv")) for n in names]
