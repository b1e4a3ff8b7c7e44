"""Adroit with point clouds: per task, SAC that records point clouds, its first 30% converted from DP3 zarr,
the point-cloud planner pre-trained on it, then SODP against that planner."""

from __future__ import annotations

from types import SimpleNamespace

from eval.reproduce_lib.markdown import fmt_cell, md_table, mean_over_tasks
from eval.reproduce_lib.outputs import finetune_numbers
from eval.reproduce_lib.plan import Plan, Planner, selection_tag
from eval.reproduce_lib.steps import Step
from eval.reproduce_lib.tables.base import Table
from eval.reproduce_lib.verdicts import Numbers, compare
from eval.runs import BIN

# docs/method.md §1: on Adroit the planner pre-trains on the first 30% of an RL agent's experience per task.
ADROIT_SELECT = "first:0.3"
ADROIT_CONFIG = "policies/sodp_adroit_pointcloud.json"


def add_steps(plan: Plan) -> None:
    p = plan.preset
    for task in p.adroit_tasks:
        planner = adroit_planner(plan, task)
        plan.evaluate(planner.step, planner.ckpt, (task,), task, env_type="adroit")
        for seed in p.seeds:
            plan.finetune_and_evaluate(planner, task, "bc", seed)


def adroit_planner(plan: Plan, task: str) -> Planner:
    """SAC recording point clouds, DP3 zarr conversion of its first 30%, the point-cloud planner."""
    p = plan.preset
    label = f"adroit-{task}"
    if label in plan.planners:
        return plan.planners[label]
    sac = f"sac_adroit-{task}_n{p.adroit_sac_steps}_seed{p.collect_seed}"
    cmd = [
        str(BIN / "lerobot-sodp-collect"),
        "--behavior=sac",
        f"--sac.steps={p.adroit_sac_steps}",
        "--env.type=adroit",
        f"--env.task={task}",
        f"--seed={p.collect_seed}",
        f"--output_dir={plan.out(sac)}",
        "--progress=false",
    ]
    meta = {"kind": "collect_adroit", "task": task, "steps": p.adroit_sac_steps, "seed": p.collect_seed}
    plan.add(Step(sac, cmd, env=plan.env(), meta=meta, provides=(f"out/{task}.zarr",)))
    data = f"data_{label}_{selection_tag(ADROIT_SELECT)}"
    repo_id = f"local/{label}"
    cmd = [
        str(BIN / "lerobot-sodp-convert"),
        "--format=dp3_zarr",
        f"--input={plan.out(sac) / f'{task}.zarr'}",
        f"--task={task}",
        f"--select={ADROIT_SELECT}",
        f"--repo_id={repo_id}",
        f"--root={plan.out(data)}",
        "--progress=false",
    ]
    meta = {"kind": "data", "tasks": (task,), "select": ADROIT_SELECT}
    plan.add(Step(data, cmd, deps=(sac,), env=plan.env(), meta=meta, provides=("out/meta/info.json",)))
    return plan.pretrain(
        label, (data, plan.out(data), repo_id), (task,), ADROIT_SELECT, p.adroit_pretrain_steps,
        ADROIT_CONFIG, "adroit",
    )  # fmt: skip


def collect(plan: Plan) -> dict:
    """Per task: the pre-trained planner's success and SODP's per seed; the verdict SODP > pre-trained."""
    p = plan.preset
    pre: Numbers = {}
    ft: Numbers = {}
    for t in p.adroit_tasks:
        planner = plan.planners[f"adroit-{t}"]
        v = plan.success(planner.step, t)
        if v is not None:
            pre[t] = [v]
        runs = finetune_numbers(plan, planner=planner.label, variant="bc", task=t)
        if runs.get(t):
            ft[t] = runs[t]
    verdict = compare("SODP > the pre-trained planner on Adroit", ft, pre, p.eval_episodes)
    return {"pretrained": pre, "finetuned_bc": ft, "verdict": verdict.to_json()}


def render(data: dict, p: SimpleNamespace) -> list[str]:
    tasks = list(p.adroit_tasks)
    pre, ft = data["pretrained"], data["finetuned_bc"]
    rows = [
        [name] + [fmt_cell(nums.get(t)) for t in tasks] + [mean_over_tasks(nums, tasks)]
        for name, nums in (("pre-trained point-cloud planner", pre), ("SODP fine-tuned (`reg=bc`)", ft))
    ]
    return [
        "## Adroit with point clouds: SODP vs the pre-trained planner",
        "",
        f"Per task: SAC for {p.adroit_sac_steps:,} steps recording point clouds, the first 30% of its "
        f"buffer (`{p.adroit_select}`) as pre-training data, {p.adroit_pretrain_steps:,} {p.train_command} "
        f"steps of `{p.adroit_config}`, then {p.adroit_ft_env_steps:,} fine-tune env steps per seed.",
        "",
        md_table(["method"] + tasks + ["mean"], rows),
        "",
        f"- {data['verdict']['text']}",
        "",
    ]


TABLE = Table("adroit", add_steps=add_steps, collect=collect, render=render)
