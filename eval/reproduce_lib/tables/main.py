"""The main table: every fine-tune variant and baseline on the fine-tune tasks, and the pipeline under it.

Its steps are the ones every other table builds on: SAC on each pre-training task (its whole replay buffer
is the data), the conversions, the multi-task planner (and a single-task one per fine-tune task), then the
core variants (SODP, PPO alone, BC-only) seed by seed, SAC from scratch, and the ablations, each run's
evaluation right after it. Its part of the report: the data, the table itself, the cost per run, whether
the paper's orderings hold, and the learning curves. Its entry sits at the top level of results.json.
"""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from eval.reproduce_lib import paper
from eval.reproduce_lib.buffers import kept_or_read
from eval.reproduce_lib.figures import aligned, mean_with_band, success_figure
from eval.reproduce_lib.markdown import fmt_cell, md_table, mean_over_tasks, minutes
from eval.reproduce_lib.outputs import (
    finetune_numbers,
    mean,
    metrics_csv,
    regulariser_updates,
    run_curve,
    wall,
)
from eval.reproduce_lib.plan import Plan
from eval.reproduce_lib.presets import CORE_VARIANTS, MAIN_SELECT, NEAR_OPTIMAL
from eval.reproduce_lib.steps import DONE, Step, step_dir
from eval.reproduce_lib.tables.base import Table
from eval.reproduce_lib.train_log import flattening, loss_curve, step_log
from eval.reproduce_lib.verdicts import FAILS, HOLDS, WITHIN_NOISE, Numbers, ordering_verdicts, outcome
from lerobot_sodp.finetune.metrics import read_metrics

NAMES = {
    "pretrained_multi": "pre-trained, multi-task (no fine-tuning)",
    "pretrained_multi_ft_steps": "pre-trained, multi-task, at the fine-tune's DDIM steps (no fine-tuning)",
    "pretrained_single": "pre-trained, single-task (no fine-tuning)",
    "bc": "SODP: PPO + BC on own successes (`reg=bc`)",
    "none": "PPO only (`reg=none`)",
    "kl": "PPO + KL to pre-trained (`reg=kl`)",
    "pretrain": "PPO + pre-training loss (`reg=pretrain`)",
    "bc_only": "BC only, no PPO (`objective=bc_only`)",
    "single_bc": "SODP from the single-task planner (`reg=bc`)",
    "sac": "SAC from scratch, same env-step budget",
}


# ---------------------------------------------------------------- steps
def add_steps(plan: Plan) -> None:
    """Data, pre-training, then the fine-tunes in priority order: the core variants seed by seed (an
    interrupted run leaves every variant with the same seeds), SAC from scratch, the ablations the same way,
    SODP from the single-task planners."""
    p = plan.preset
    all_tasks = tuple(p.pretrain_tasks)
    # (1)+(2) data: the multi-task halves, single-task first halves
    for t in all_tasks:
        plan.sac(t, p.sac_steps, p.collect_seed)
    if p.baseline_sac_steps == p.sac_steps:
        # the data runs are SAC's row: evaluated while their models are here (the ledger does not keep them)
        _add_sac_baselines(plan)
    plan.dataset(all_tasks, MAIN_SELECT)
    plan.dataset(all_tasks, NEAR_OPTIMAL)
    for t in p.finetune_tasks if p.single_task_planners else ():
        plan.dataset((t,), MAIN_SELECT)
    # (3) pre-training: multi-task first (the critical path), then single-task
    multi = plan.planner(all_tasks, MAIN_SELECT, p.pretrain_steps)
    singles = {
        t: plan.planner((t,), MAIN_SELECT, p.single_task_steps)
        for t in p.finetune_tasks
        if p.single_task_planners
    }
    plan.evaluate(multi.step, multi.ckpt, all_tasks, "all")
    if p.ft_ddim_steps is not None:  # what the fine-tune's shorter chain costs before any update
        plan.evaluate(multi.step, multi.ckpt, tuple(p.finetune_tasks), "ft", ddim_steps=p.ft_ddim_steps)
    for t, single in singles.items():
        plan.evaluate(single.step, single.ckpt, (t,), t)
    # (4)+(5) fine-tuning and evaluation
    core = [v for v in p.variants if v in CORE_VARIANTS]
    ablations = [v for v in p.variants if v not in CORE_VARIANTS]
    for group in (core, ablations):
        seeds = sorted({seed for v in group for seed in p.seeds_of(v)})
        for seed in seeds:
            for variant in (v for v in group if seed in p.seeds_of(v)):
                for task in p.finetune_tasks:
                    plan.finetune_and_evaluate(multi, task, variant, seed)
        if group is core:
            _add_sac_baselines(plan)
    if p.single_task_finetune:
        for seed in p.seeds_of("single_bc"):
            for t, single in singles.items():
                plan.finetune_and_evaluate(single, t, "bc", seed)


def _add_sac_baselines(plan: Plan) -> None:
    """SAC from scratch with the baseline budget (seed == collect_seed and the same budget: the data run)."""
    for seed in plan.preset.baseline_seeds:
        for task in plan.preset.finetune_tasks:
            plan.evaluate_sac(plan.sac(task, plan.preset.baseline_sac_steps, seed), task)


def main_runs(plan: Plan) -> list[Step]:
    """The main table's fine-tunes of the multi-task planner (each variant's seeds on each fine-tune task),
    in plan order: what the other tables compare against."""
    p = plan.preset
    return [
        s
        for s in plan.find(kind="finetune", planner="multi")
        if s.meta["variant"] in p.variants
        and s.meta["task"] in p.finetune_tasks
        and s.meta["seed"] in p.seeds_of(s.meta["variant"])
    ]


# ---------------------------------------------------------------- results
def collect(plan: Plan) -> dict:
    p = plan.preset
    main = main_numbers(plan)
    singles = ["single_bc"] if p.single_task_finetune else []
    ft_steps_row = ["pretrained_multi_ft_steps"] if p.ft_ddim_steps else []
    return {
        "data": _data(plan),
        "main": main,
        "main_methods": [
            "pretrained_multi",
            *ft_steps_row,
            "pretrained_single",
            *p.variants,
            *singles,
            *(curve_row(n) for n in p.sac_curve_rows),
            "sac",
        ],
        "no_op": {v: no_op_tasks(plan, v) for v in ("bc", "bc_only") if v in p.variants},
        "verdicts": [v.to_json() for v in ordering_verdicts(main, p.eval_episodes)],
        "costs": _costs(plan),
        "pretrain_loss": _pretrain_loss(plan),
        "curves": _curves(plan),
    }


def main_numbers(plan: Plan) -> dict[str, Numbers]:
    """method -> task -> success per seed: the pre-trained planners, each variant, SAC from scratch."""
    p = plan.preset
    multi = plan.planners["multi"]
    table: dict[str, Numbers] = {
        "pretrained_multi": {},
        "pretrained_multi_ft_steps": {},
        "pretrained_single": {},
    }
    for t in p.finetune_tasks:
        v = plan.success(multi.step, t)
        if v is not None:
            table["pretrained_multi"][t] = [v]
        v = plan.success(multi.step, t, ddim_steps=p.ft_ddim_steps) if p.ft_ddim_steps else None
        if v is not None:
            table["pretrained_multi_ft_steps"][t] = [v]
        single = plan.planners.get(f"single-{t}")
        v = plan.success(single.step, t) if single else None
        if v is not None:
            table["pretrained_single"][t] = [v]
    for variant in p.variants:  # the transfer table's runs share planner and variant: keep the main tasks
        runs = finetune_numbers(plan, planner="multi", variant=variant)
        table[variant] = {t: v for t, v in runs.items() if t in p.finetune_tasks}
    table["single_bc"] = {}
    for t in p.finetune_tasks:
        runs = finetune_numbers(plan, planner=f"single-{t}", variant="bc", task=t)
        if runs.get(t):
            table["single_bc"][t] = runs[t]
    for n in p.sac_curve_rows:
        table[curve_row(n)] = sac_curve_numbers(plan, n)
    table["sac"] = {}
    for s in plan.find(kind="sac", steps=p.baseline_sac_steps):
        if s.meta["task"] in p.finetune_tasks and s.meta["seed"] in p.baseline_seeds:
            v = plan.success(s.name, s.meta["task"])
            if v is not None:
                table["sac"].setdefault(s.meta["task"], []).append(v)
    return table


def curve_row(env_steps: int) -> str:
    return f"sac_at_{env_steps}"


def sac_curve_numbers(plan: Plan, env_steps: int) -> Numbers:
    """task -> [the data run's learning-curve success at `env_steps`, in %] for each finished data run whose
    curve has that point."""
    p = plan.preset
    out: Numbers = {}
    for task in p.finetune_tasks:
        name = plan.sac(task, p.sac_steps, p.collect_seed)
        path = plan.out(name) / f"{task}_curve.json"
        if not (step_dir(plan.work, name) / DONE).exists() or not path.exists():
            continue
        points = {pt["env_steps"]: pt["success_rate"] for pt in json.loads(path.read_text())["points"]}
        if env_steps in points:
            out[task] = [100.0 * points[env_steps]]
    return out


def no_op_tasks(plan: Plan, variant: str) -> dict[str, list[int]]:
    """task -> [runs of `variant` (multi-task planner) that never applied their regulariser, finished runs],
    for the tasks with at least one such run."""
    counts: dict[str, list[int]] = {}
    for s in plan.find(kind="finetune", planner="multi", variant=variant):
        updates = regulariser_updates(plan, s.name)
        if updates is not None:
            c = counts.setdefault(s.meta["task"], [0, 0])
            c[0] += int(updates == 0)
            c[1] += 1
    return {t: c for t, c in counts.items() if c[0]}


def _data(plan: Plan) -> dict[str, dict | None]:
    """task -> buffer stats of the whole buffer and its two halves (None: the buffer is missing)."""
    out: dict[str, dict | None] = {}
    for t in plan.preset.pretrain_tasks:
        stats = kept_or_read(plan.sac_buffer(t))
        out[t] = None if stats["all"] is None else stats
    return out


def _pretrain_loss(plan: Plan) -> dict | None:
    """The multi-task planner's logged loss curve and whether it flattened (None: not trained yet)."""
    multi = plan.planners["multi"]
    folder = step_dir(plan.work, multi.step)
    if not (folder / DONE).exists():
        return None
    curve = loss_curve(step_log(folder))
    return {"curve": curve, "flattening": flattening(curve)} if curve else None


def _ft_cost(plan: Plan, planners: tuple[str, ...], **meta) -> dict[str, float | None]:
    """Mean fine-tune env steps, seeding env steps and wall seconds per run of `planners` matching `meta`
    (all None when no run finished)."""
    steps, seeding, walls = [], [], []
    found = [s for label in planners for s in plan.find(kind="finetune", planner=label, **meta)]
    for s in found:
        if s.meta["task"] not in plan.preset.finetune_tasks:
            continue
        csv_path = metrics_csv(plan, s.name)
        if csv_path is not None:
            rows = read_metrics(csv_path)
            if rows:
                steps.append(float(rows[-1]["env_steps"]))
                seeding.append(float(rows[-1]["seed_env_steps"]))
            walls.append(wall(plan, s.name))
    if not steps:
        return {"env_steps": None, "seed_env_steps": None, "wall_s": None}
    return {"env_steps": mean(steps), "seed_env_steps": mean(seeding), "wall_s": mean(walls)}


def _costs(plan: Plan) -> dict:
    p = plan.preset
    tasks = list(p.finetune_tasks)
    pretrain = []
    for label in ("multi", *(f"single-{t}" for t in tasks)):
        planner = plan.planners.get(label)
        if planner:
            pretrain.append(
                {"planner": label, "gradient_steps": planner.steps, "wall_s": wall(plan, planner.step)}
            )
    finetune = [{"method": v, **_ft_cost(plan, ("multi",), variant=v)} for v in p.variants]
    if p.single_task_finetune:
        planners = tuple(f"single-{t}" for t in tasks)
        finetune.append({"method": "single_bc", **_ft_cost(plan, planners, variant="bc")})
    sac_walls = [
        wall(plan, s.name)
        for s in plan.find(kind="sac", steps=p.baseline_sac_steps)
        if s.meta["task"] in tasks
    ]
    sac = {"env_steps": p.baseline_sac_steps, "wall_s": mean([w for w in sac_walls if w])}
    return {"pretrain": pretrain, "finetune": finetune, "sac": sac}


def _curves(plan: Plan) -> dict[str, dict[str, list[list[tuple[float, float]]]]]:
    """task -> variant -> the eval curve of each finished multi-task fine-tune run (learning curves)."""
    p = plan.preset
    out: dict[str, dict[str, list[list[tuple[float, float]]]]] = {}
    for task in p.finetune_tasks:
        out[task] = {}
        for variant in p.variants:
            runs = plan.find(kind="finetune", planner="multi", variant=variant, task=task)
            out[task][variant] = [c for s in runs if (c := run_curve(plan, s.name)) is not None]
    return out


# ---------------------------------------------------------------- rendering
def sac_budget(p: SimpleNamespace) -> int:
    """Env steps of the SAC-from-scratch runs (results.json of an earlier version: the fine-tune budget)."""
    return getattr(p, "baseline_sac_steps", p.ft_env_steps)


def figure_tasks(results: dict) -> list[str]:
    """Fine-tune tasks that get a learning-curve PNG: some finished run has an eval curve, or SAC a number."""
    main = results["main"]
    return [
        task
        for task, by_variant in results["curves"].items()
        if any(c for curves in by_variant.values() for c in curves) or main["sac"].get(task)
    ]


def render(r: dict, p: SimpleNamespace) -> list[str]:
    """The data, the main table, the preset's goals, the cost per run and the orderings (`r`: the whole
    results.json)."""
    sections = (_data_section, _main_table, _goals_section, _costs_section)
    return [line for section in sections for line in section(r, p)] + _orderings(r, p)


def _data_section(r: dict, p: SimpleNamespace) -> list[str]:
    rows = []
    for t, stats in r["data"].items():
        if stats is None:
            rows.append([t, "-", "-", "-"])
            continue
        rows.append(
            [t]
            + [
                f"{d['episodes']} ep, {d['transitions']:,} tr, {d['success_share']:.0f}% succ"
                for d in (stats[s] for s in ("all", p.main_select, p.near_optimal))
            ]
        )
    return [
        "## Data",
        "",
        "Episodes, transitions and share of episodes reaching success in each SAC replay buffer:",
        "",
        md_table(["task", "whole buffer", "first 50% (pre-training)", "last 50% (near-optimal)"], rows),
        "",
    ]


def _name(key: str, p: SimpleNamespace) -> str:
    """A method's row label; SAC's says its budget when it is not the fine-tune's."""
    if key == "sac" and sac_budget(p) != p.ft_env_steps:
        return f"SAC from scratch, {sac_budget(p):,} env steps (the data runs)"
    if key.startswith("sac_at_"):
        episodes = next((a.split("=")[1] for a in p.sac_args if a.startswith("--sac.eval_episodes=")), "?")
        return (
            f"SAC from scratch, {int(key.removeprefix('sac_at_')):,} env steps (the data runs' learning "
            f"curve, {episodes} episodes)"
        )
    return NAMES[key]


def _paper_rows(tasks: list[str]) -> list[list[str]]:
    """The paper's MT10 rows: per task where its MT10 set has the task, its means over its own ten."""
    sodp = paper.sodp_mt10_row(tasks)
    return [
        [
            "the paper: SODP, sub-optimal pre-training",
            *(f"{sodp[t]:.1f}" if t in sodp else "-" for t in tasks),
            f"{paper.MT10_MEANS['bc']:.2f} (its 10 tasks)",
        ],
        [
            "the paper: single-task SAC",
            *("-" for _ in tasks),
            f"{paper.MT10_MEANS['sac']:.2f} (its 10 tasks)",
        ],
    ]


def _main_table(r: dict, p: SimpleNamespace) -> list[str]:
    tasks = list(p.finetune_tasks)
    rows = []
    for key in r["main_methods"]:
        nums = r["main"].get(key, {})
        no_op = r["no_op"].get(key, {})
        cells = []
        for t in tasks:
            cell = fmt_cell(nums.get(t))
            if no_op.get(t):
                count, runs = no_op[t]
                seeds = f"{count} of {runs} finished seed{'s' if runs > 1 else ''}"
                cell = (
                    f"no-op ({seeds}: no success to imitate)"
                    if key == "bc_only" and cell == "-"
                    else f"{cell} (BC no-op in {seeds})"
                )
            cells.append(cell)
        rows.append([_name(key, p), *cells, mean_over_tasks(nums, tasks)])
    lines = [
        "## Main table: success (%) on the fine-tune tasks",
        "",
        md_table(["method", *tasks, "mean"], rows + _paper_rows(tasks)),
        "",
        "The paper's rows (docs/method.md, \"4. The paper's numbers we compare against\") come from its own "
        "choice of ten Meta-World tasks: per task where it shares ours, and its means over its ten.",
        "",
    ]
    if any(r["no_op"].values()):
        lines += [
            "A no-op regulariser made 0 updates: the target buffer stayed empty (no pre-trained rollout, "
            "seeding episode or fine-tune episode succeeded), so BC-only trained nothing and its cell is no "
            "number; the verdicts leave those tasks out.",
            "",
        ]
    return lines


def goal_checks(r: dict, p: SimpleNamespace) -> list[dict]:
    """Each of the preset's goals against the numbers: measured value and met (None: not measured yet)."""
    tasks = list(p.finetune_tasks)
    checks = []
    for goal, threshold in getattr(p, "goals", ()):
        if goal == "first_half_successes":
            stats = [s for s in r["data"].values() if s is not None]
            complete = len(stats) == len(r["data"])
            value = sum(s[p.main_select]["success_share"] > 0 for s in stats) if complete else None
            what = f"tasks whose pre-training half holds a success (of {len(r['data'])})"
        else:
            method = goal.removesuffix("_mean")
            means = [np.mean(v) for t in tasks if (v := r["main"].get(method, {}).get(t))]
            value = float(np.mean(means)) if len(means) == len(tasks) else None
            what = f"mean success (%) of {_name(method, p)}"
        met = None if value is None else value >= threshold
        checks.append({"goal": goal, "what": what, "threshold": threshold, "value": value, "met": met})
    return checks


def _goals_section(r: dict, p: SimpleNamespace) -> list[str]:
    checks = goal_checks(r, p)
    if not checks:
        return []
    rows = []
    for c in checks:
        if c["met"] is None:
            verdict, value = "not measured yet", "-"
        else:
            value = f"{c['value']:.1f}" if isinstance(c["value"], float) else str(c["value"])
            verdict = "met" if c["met"] else f"missed by {c['threshold'] - c['value']:.1f}"
        rows.append([c["what"], f">= {c['threshold']:g}", value, verdict])
    return ["## Goals", "", md_table(["goal", "target", "measured", "verdict"], rows), ""]


def _costs_section(r: dict, p: SimpleNamespace) -> list[str]:
    costs = r["costs"]
    rows = [
        [
            f"pre-training `{c['planner']}`",
            f"{c['gradient_steps']:,} gradient steps",
            "-",
            minutes(c["wall_s"]),
        ]
        for c in costs["pretrain"]
    ]
    for c in costs["finetune"]:
        if c["env_steps"] is None:
            rows.append([NAMES[c["method"]], "-", "-", "-"])
        else:
            rows.append([NAMES[c["method"]], f"{c['env_steps']:,.0f}", f"{c['seed_env_steps']:,.0f}",
                         f"{c['wall_s'] / 60:.1f}"])  # fmt: skip
    rows.append([_name("sac", p), f"{costs['sac']['env_steps']:,}", "-", minutes(costs["sac"]["wall_s"])])
    return [
        "## Cost per run",
        "",
        md_table(
            (
                [
                    "run",
                    "env steps (all, seeding included)",
                    "of which target-buffer seeding",
                    "wall min per run",
                ]
                if getattr(p, "seeding_in_budget", False)
                else ["run", "env steps (fine-tune)", "env steps (target-buffer seeding)", "wall min per run"]
            ),
            rows,
        ),
        "",
        *_pretrain_loss_lines(r.get("pretrain_loss")),
        f"Up to {p.parallel} fine-tune, SAC or evaluation runs ran side by side (one core each); "
        f"{p.train_command} took {p.train_slots} cores. Wall times are per run, so they include that "
        "sharing.",
        "",
    ]


def _pretrain_loss_lines(loss: dict | None) -> list[str]:
    if not loss:
        return []
    points = ", ".join(f"{loss_:.3f} at {step:,}" for step, loss_ in loss["curve"])
    flat = loss["flattening"]
    if flat is None:
        verdict = "too few logged points to judge flattening"
    else:
        verdict = (
            f"the last fifth of the points vs the fifth before: {100 * flat['change']:+.1f}%, "
            + ("flattened" if flat["flattened"] else "not flattened")
            + f" (flattened: within {100 * flat['tolerance']:.0f}%; `eval/reproduce_lib/train_log.py`)"
        )
    return [f"Multi-task pre-training loss: {points}; {verdict}.", ""]


def _orderings(r: dict, p: SimpleNamespace) -> list[str]:
    # judged again from the stored numbers, so a report of any date reads with today's three verdicts
    verdicts = [v.to_json() for v in ordering_verdicts(r["main"], p.eval_episodes)]
    lines = ["## Does the paper's ordering hold here?", ""]
    lines += [
        f"- {v['text']}" + (f" *({paper.CLAIMS[v['claim']]}.)*" if v["claim"] in paper.CLAIMS else "")
        for v in verdicts
    ]
    measured = [v for v in verdicts if v["holds"] is not None]
    by_outcome = {o: [v["claim"] for v in measured if outcome(v) == o] for o in (HOLDS, WITHIN_NOISE, FAILS)}
    lines += [
        "",
        f"In short, of {len(measured)} measured orderings: "
        + "; ".join(f"{len(c)} {o}" + (f" ({', '.join(c)})" if c else "") for o, c in by_outcome.items())
        + ".",
        "",
        "Multi- vs single-task is compared twice on the fine-tune tasks: between the pre-trained planners, "
        "and after SODP fine-tuning of each (same budget and seeds); the transfer table, when run, compares "
        "them after fine-tuning on unseen tasks.",
        "",
    ]
    return lines


def plot_curves(results: dict, out_dir: Path) -> list[Path]:
    """One PNG per fine-tune task: deterministic eval success vs env steps, mean over seeds, per variant."""
    p = SimpleNamespace(**results["settings"])
    main = results["main"]
    paths = []
    for task in figure_tasks(results):
        path = Path(out_dir) / f"learning_curve_{task}.png"
        title = f"{task}: {p.name} preset, deterministic DDIM evaluation"
        xlabel = "fine-tune environment steps (target-buffer seeding included)"
        with success_figure(path, title, xlabel) as ax:
            for variant, curves in results["curves"][task].items():
                curves = [c for c in curves if c]
                if not curves:
                    continue
                xs, ys = aligned(curves)
                start = main["pretrained_multi"].get(task)
                if start:
                    xs = np.concatenate(([0.0], xs))
                    ys = np.concatenate((np.full((len(ys), 1), start[0]), ys), 1)
                mean_with_band(ax, xs, ys, f"{variant} ({len(curves)} seed(s))")
            sac = main["sac"].get(task)
            if sac:
                ax.plot(
                    [sac_budget(p)], [np.mean(sac)], "k*", markersize=12, label="SAC from scratch (final)"
                )
            single = main["pretrained_single"].get(task)
            if single:
                ax.plot([0], single, "s", color="gray", label="pre-trained single-task")
        paths.append(path)
    return paths


TABLE = Table("main", add_steps=add_steps, collect=collect, render=render, figures=plot_curves)
