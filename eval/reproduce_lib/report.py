"""`report.md` and the files beside it, in three parts: collect, draw and copy, render.

`results.collect_results` reads the finished steps' outputs into the dict written as results.json,
`attachments` draws the learning curves from that dict and copies the metrics CSVs, and `render.render_report`
turns the dict into report.md's text. `rewrite_report` redoes the last two from results.json alone, for a
results folder whose work folder is gone.
"""

from __future__ import annotations

from pathlib import Path

from reproduce_lib.attachments import copy_metrics, plot_curves, plot_multitask
from reproduce_lib.plan import Plan
from reproduce_lib.render import render_report
from reproduce_lib.results import collect_results, read_results, write_results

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
    plot_curves(results, results_dir)
    plot_multitask(results, results_dir)
    report = results_dir / REPORT
    report.write_text(render_report(results))
    return report
