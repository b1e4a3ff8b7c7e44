"""The files beside report.md: learning-curve PNGs (drawn from results.json's curve data, so a re-render
draws them again) and a copy of each fine-tune run's metrics.csv (from the work folder, so only when
collecting)."""

from __future__ import annotations

import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
from reproduce_lib.plan import Plan
from reproduce_lib.render import figure_tasks, sac_budget


def plot_curves(results: dict, out_dir: Path) -> list[Path]:
    """One PNG per fine-tune task: deterministic eval success vs env steps, mean over seeds, per variant."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = SimpleNamespace(**results["settings"])
    main = results["main"]
    paths = []
    for task in figure_tasks(results):
        fig, ax = plt.subplots(figsize=(6.5, 4.2))
        for variant, curves in results["curves"][task].items():
            curves = [c for c in curves if c]
            if not curves:
                continue
            n = min(len(c) for c in curves)
            xs = np.mean([[x for x, _ in c[:n]] for c in curves], axis=0)
            ys = np.array([[y for _, y in c[:n]] for c in curves])
            start = main["pretrained_multi"].get(task)
            if start:
                xs, ys = np.concatenate(([0.0], xs)), np.concatenate((np.full((len(ys), 1), start[0]), ys), 1)
            line = ax.plot(xs, ys.mean(0), "o-", label=f"{variant} ({len(curves)} seed(s))")[0]
            if len(curves) > 1:
                ax.fill_between(xs, ys.min(0), ys.max(0), color=line.get_color(), alpha=0.15)
        sac = main["sac"].get(task)
        if sac:
            ax.plot([sac_budget(p)], [np.mean(sac)], "k*", markersize=12, label="SAC from scratch (final)")
        single = main["pretrained_single"].get(task)
        if single:
            ax.plot([0], single, "s", color="gray", label="pre-trained single-task")
        ax.set_xlabel("fine-tune environment steps (target-buffer seeding included)")
        ax.set_ylabel("success rate (%)")
        ax.set_ylim(-2, 102)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="best")
        ax.set_title(f"{task}: {p.name} preset, deterministic DDIM evaluation")
        fig.tight_layout()
        path = Path(out_dir) / f"learning_curve_{task}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        paths.append(path)
    return paths


def plot_multitask(results: dict, out_dir: Path) -> Path | None:
    """learning_curve_multitask.png: each task's eval success in the one multi-task run vs its per-task copy,
    against env steps per task, mean over seeds."""
    data = results["extra"].get("multitask")
    if not data or not any(c for curves in data["curves"].values() for c in curves):
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for task in data["tasks"]:
        color = None
        for key, style, what in (("copy_curves", "o-", "per-task copy"), ("curves", "s--", "one planner")):
            curves = [c for c in data[key][task] if c]
            if not curves:
                continue
            n = min(len(c) for c in curves)
            xs = np.mean([[x for x, _ in c[:n]] for c in curves], axis=0)
            ys = np.mean([[y for _, y in c[:n]] for c in curves], axis=0)
            line = ax.plot(xs, ys, style, color=color, label=f"{task}: {what}", alpha=0.85)[0]
            color = line.get_color()
    ax.set_xlabel("fine-tune environment steps per task")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(-2, 102)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    ax.set_title("one multi-task fine-tune vs per-task copies (deterministic DDIM evaluation)")
    fig.tight_layout()
    path = Path(out_dir) / "learning_curve_multitask.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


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
