"""Data quality: planners pre-trained on other parts of the SAC buffers (the first 10 or 20%, the
near-optimal last half) beside the main one's first half, before and after SODP fine-tuning."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from eval.reproduce_lib.buffers import buffer_stats
from eval.reproduce_lib.markdown import fmt_cell, md_table, percent
from eval.reproduce_lib.outputs import finetune_numbers
from eval.reproduce_lib.plan import Plan, selection_tag
from eval.reproduce_lib.presets import MAIN_SELECT, NEAR_OPTIMAL
from eval.reproduce_lib.tables.base import Table


def add_steps(plan: Plan) -> None:
    """A planner per selection, evaluated on the fine-tune tasks; then SODP from each, seed by seed."""
    p = plan.preset
    tasks = tuple(p.pretrain_tasks)
    planners = []
    for sel in (*p.quality_selections, NEAR_OPTIMAL):
        planners.append(plan.planner(tasks, sel, p.pretrain_steps))
        plan.evaluate(planners[-1].step, planners[-1].ckpt, tuple(p.finetune_tasks), "ft")
    for seed in p.seeds:
        for planner in planners:
            for task in p.finetune_tasks:
                plan.finetune_and_evaluate(planner, task, "bc", seed)


def collect(plan: Plan) -> dict:
    """selection -> its planner's success before and after fine-tuning, and its buffers' statistics."""
    p = plan.preset
    tasks = list(p.finetune_tasks)
    data = {}
    for sel in (*p.quality_selections, MAIN_SELECT, NEAR_OPTIMAL):
        label = "multi" if sel == MAIN_SELECT else f"multi-{selection_tag(sel)}"
        planner = plan.planners.get(label)
        if planner is None:
            continue
        pre = {t: plan.success(planner.step, t) for t in tasks}
        runs = finetune_numbers(plan, planner=label, variant="bc")  # "multi" also has the transfer runs
        ft = {t: v for t, v in runs.items() if t in tasks}
        buffers = [buffer_stats(plan.sac_buffer(t), sel) for t in p.pretrain_tasks]
        data[sel] = {"pretrained": pre, "finetuned_bc": ft, "buffers": buffers}
    return data


def render(data: dict, p: SimpleNamespace) -> list[str]:
    tasks = list(p.finetune_tasks)
    rows = []
    for sel, d in data.items():
        stats = d["buffers"]
        share = (
            f"{sum(s['transitions'] for s in stats):,} tr, "
            f"{np.mean([s['success_share'] for s in stats]):.0f}% succ"
            if all(stats)
            else "-"
        )
        pre, ft = d["pretrained"], d["finetuned_bc"]
        rows.append(
            [f"`{sel}`" + (" (near-optimal)" if sel == p.near_optimal else ""), share]
            + [percent(pre[t]) for t in tasks]
            + [fmt_cell(ft.get(t)) for t in tasks]
        )
    header = (
        ["data", "size, episode success"] + [f"{t} pre-trained" for t in tasks] + [f"{t} SODP" for t in tasks]
    )
    return ["## Data quality: which part of the SAC buffers the planner is pre-trained on", "",
            md_table(header, rows), ""]  # fmt: skip


TABLE = Table("quality", add_steps=add_steps, collect=collect, render=render)
