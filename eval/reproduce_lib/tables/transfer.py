"""Transfer to tasks outside the pre-training data: the multi-task planner against the first fine-tune
task's single-task planner, zero-shot and after SODP fine-tuning on each unseen task."""

from __future__ import annotations

from types import SimpleNamespace

from eval.reproduce_lib.markdown import fmt_cell, md_table, percent
from eval.reproduce_lib.outputs import finetune_numbers
from eval.reproduce_lib.plan import Plan
from eval.reproduce_lib.tables.base import Table
from eval.reproduce_lib.verdicts import compare


def _source(p) -> str:
    """The single-task planner compared with the multi-task one."""
    return f"single-{p.finetune_tasks[0]}"


def add_steps(plan: Plan) -> None:
    p = plan.preset
    if _source(p) not in plan.planners:
        raise ValueError(
            f"--tables=transfer compares with a single-task planner; preset {p.name} pre-trains none "
            "(single_task_planners=False)"
        )
    for planner in (plan.planners["multi"], plan.planners[_source(p)]):
        plan.evaluate(planner.step, planner.ckpt, tuple(p.transfer_tasks), "transfer")
        for seed in p.seeds:
            for task in p.transfer_tasks:
                plan.finetune_and_evaluate(planner, task, "bc", seed)


def collect(plan: Plan) -> dict:
    """Per planner: zero-shot and fine-tuned success on each unseen task; the verdict multi > single."""
    p = plan.preset
    tasks = list(p.transfer_tasks)
    data: dict = {}
    for label in ("multi", _source(p)):
        planner = plan.planners[label]
        zero = {t: plan.success(planner.step, t) for t in tasks}
        runs = finetune_numbers(plan, planner=label, variant="bc")  # also has the main table's tasks
        data[label] = {"zero_shot": zero, "finetuned_bc": {t: v for t, v in runs.items() if t in tasks}}
    data["verdict"] = compare(
        "multi-task > single-task pre-training (after fine-tuning on unseen tasks)",
        data["multi"]["finetuned_bc"],
        data[_source(p)]["finetuned_bc"],
        p.eval_episodes,
    ).to_json()
    return data


def render(data: dict, p: SimpleNamespace) -> list[str]:
    tasks = list(p.transfer_tasks)
    rows = []
    for label in ("multi", _source(p)):
        zero, ft = data[label]["zero_shot"], data[label]["finetuned_bc"]
        name = "multi-task planner" if label == "multi" else f"single-task planner ({p.finetune_tasks[0]})"
        rows.append([f"{name}, zero-shot"] + [percent(zero[t]) for t in tasks])
        rows.append([f"{name} + SODP fine-tune"] + [fmt_cell(ft.get(t)) for t in tasks])
    return [
        "## Transfer to tasks outside the pre-training data",
        "",
        md_table(["planner"] + tasks, rows),
        "",
        f"- {data['verdict']['text']}",
        "",
    ]


TABLE = Table("transfer", add_steps=add_steps, collect=collect, render=render)
