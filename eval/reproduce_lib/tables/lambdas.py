"""Lambda sensitivity: SODP on one task (the preset's `lambda_on`) with each BC weight of the preset; the
lambda = 1 run is the main table's `bc` run."""

from __future__ import annotations

from types import SimpleNamespace

from eval.reproduce_lib.markdown import fmt_cell, md_table
from eval.reproduce_lib.outputs import finetune_numbers
from eval.reproduce_lib.plan import Plan, weight_tag
from eval.reproduce_lib.tables.base import Table


def add_steps(plan: Plan) -> None:
    p = plan.preset
    multi = plan.planners["multi"]
    for seed in p.seeds:
        for lam in p.lambdas:
            plan.finetune_and_evaluate(multi, p.lambda_on, f"bc_lam{weight_tag(lam)}", seed)


def collect(plan: Plan) -> dict:
    """The task, and lambda -> its success per seed."""
    p = plan.preset
    task = p.lambda_on
    data = {}
    for lam in p.lambdas:
        variant = "bc" if lam == 1.0 else f"bc_lam{weight_tag(lam)}"
        vals = finetune_numbers(plan, planner="multi", variant=variant, task=task).get(task)
        data[weight_tag(lam)] = vals or []
    return {"task": task, "success": data}


def render(data: dict, p: SimpleNamespace) -> list[str]:
    rows = [[lam, fmt_cell(vals)] for lam, vals in data["success"].items()]
    return [
        f"## Lambda (BC weight) sensitivity on {data['task']}",
        "",
        md_table(["lambda", "success (%)"], rows),
        "",
    ]


TABLE = Table("lambda", add_steps=add_steps, collect=collect, render=render)
