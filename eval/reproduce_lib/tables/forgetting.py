"""Forgetting: the main table's runs scored on the pre-training tasks they were not fine-tuned on, against
the multi-task planner before fine-tuning.

Its evaluations come last in the plan: a clone that reaches them without the (uncommitted) fine-tuned
checkpoints runs those fine-tunes again for them. On other numerics (another CPU: bf16 or fp32 under
`--finetune.precision=auto`) such a rerun is a new run of the same config; the run log says so
(`rebuilt_differences` in eval/reproduce_lib/steps.py). So each evaluation scores the fine-tuned task too,
and the table shows that score beside the main table's: the two agree when the scored checkpoint is the
main table's run, and differ when it is a rerun.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from eval.reproduce_lib.markdown import fmt_cell, md_table
from eval.reproduce_lib.plan import Plan
from eval.reproduce_lib.tables.base import Table
from eval.reproduce_lib.tables.main import main_runs


def add_steps(plan: Plan) -> None:
    """Each main-table run of the preset's forgetting tasks, variants and seeds on every other pre-training
    task."""
    p = plan.preset
    chosen = {"task": p.forgetting_tasks, "variant": p.forgetting_variants, "seed": p.forgetting_seeds}
    for run in main_runs(plan):
        meta = run.meta
        if any(allowed is not None and meta[key] not in allowed for key, allowed in chosen.items()):
            continue
        others = tuple(t for t in p.pretrain_tasks if t != meta["task"])
        if others:
            plan.evaluate(run.name, plan.ft_ckpt(run.name), (meta["task"], *others), "all")


def collect(plan: Plan) -> dict:
    """fine-tuned-on task -> the planner's success on each other task before, and per variant the mean over
    the other tasks per seed after."""
    p = plan.preset
    multi = plan.planners["multi"]
    data = {}
    for task in p.finetune_tasks:
        others = [t for t in p.pretrain_tasks if t != task]
        before = [plan.success(multi.step, t) for t in others]
        data[task] = {"pretrained": [b for b in before if b is not None]}
        for variant in p.variants:
            per_seed, own = [], []
            for s in plan.find(kind="finetune", planner="multi", variant=variant, task=task):
                # "all": this table's evaluation, whose checkpoint is a rerun when the fine-tune was rebuilt
                mine, *vals = (plan.success(s.name, t, label="all") for t in [task, *others])
                if vals and all(v is not None for v in vals):
                    per_seed.append(float(np.mean(vals)))
                    own.append((mine, plan.success(s.name, task, label=task)))
            data[task][variant] = per_seed
            data[task][f"{variant}/own"] = own
    return data


def render(data: dict, p: SimpleNamespace) -> list[str]:
    header = ["fine-tuned on", "other tasks, pre-trained"]
    for v in p.variants:
        header += [f"other tasks after `{v}`", f"own task: scored checkpoint / main table (`{v}`)"]
    rows = []
    for task, runs in data.items():
        others = [t for t in p.pretrain_tasks if t != task]
        before = runs["pretrained"]
        row = [task, f"{np.mean(before):.1f}" if len(before) == len(others) and before else "-"]
        for variant in p.variants:
            own = runs.get(f"{variant}/own", [])
            pairs = ", ".join(f"{_pct(mine)} / {_pct(main)}" for mine, main in own)
            row += [fmt_cell(runs[variant]), pairs or "-"]
        rows.append(row)
    return [
        "## Forgetting: success (%) on the other pre-training tasks",
        "",
        "Mean success over the pre-training tasks a model was *not* fine-tuned on, before (the multi-task "
        "planner) and after fine-tuning on the row's task (mean ± std over seeds). Beside it, per seed, the "
        "scored checkpoint's success on its own task and the main table's: they differ when the fine-tune "
        "was run again for this table (a clone without the fine-tuned checkpoints, on other numerics), "
        "and then the row measures that rerun.",
        "",
        md_table(header, rows),
        "",
    ]


def _pct(value: float | None) -> str:
    return "-" if value is None else f"{value:.0f}"


TABLE = Table("forgetting", add_steps=add_steps, collect=collect, render=render)
