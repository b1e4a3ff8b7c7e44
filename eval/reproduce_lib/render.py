"""Rendering: a results.json dict -> the text of report.md, reading nothing else.

Pure, so a report can be rebuilt from results.json alone (and tested on it); the numbers are formatted here
and nowhere else: the dict keeps them raw (seconds, per-seed percentages), the verdicts' texts as judged.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
from reproduce_lib.verdicts import Numbers, mean_std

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


# ---------------------------------------------------------------- markdown pieces
def fmt_cell(values: list[float] | None) -> str:
    if not values:
        return "-"
    m, s = mean_std(values)
    return f"{m:.1f}" if s is None else f"{m:.1f} ± {s:.1f}"


def md_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _mean_over_tasks(numbers: Numbers, tasks) -> str:
    means = [mean_std(numbers[t])[0] for t in tasks if numbers.get(t)]
    return f"{np.mean(means):.1f}" if len(means) == len(tasks) and means else "-"


def _minutes(wall_s: float | None) -> str:
    """Wall minutes of a run, "-" when there is no (or a zero) wall time."""
    return f"{wall_s / 60:.1f}" if wall_s else "-"


def _percent(value: float | None) -> str:
    return f"{value:.1f}" if value is not None else "-"


def figure_tasks(results: dict) -> list[str]:
    """Fine-tune tasks that get a learning-curve PNG: some finished run has an eval curve, or SAC a number."""
    main = results["main"]
    return [
        task
        for task, by_variant in results["curves"].items()
        if any(c for curves in by_variant.values() for c in curves) or main["sac"].get(task)
    ]


# ---------------------------------------------------------------- sections
def sac_budget(p: SimpleNamespace) -> int:
    """Env steps of the SAC-from-scratch runs (results.json of an earlier version: the fine-tune budget)."""
    return getattr(p, "baseline_sac_steps", p.ft_env_steps)


def _header(r: dict, p: SimpleNamespace) -> list[str]:
    seeds_txt = ", ".join(map(str, p.seeds))
    sac_steps = sac_budget(p)
    lines = [
        f"# SODP reproduction: `{p.name}` preset",
        "",
        f"Generated {r['generated']} by "
        f"`python eval/reproduce.py --preset={p.name} --tables={','.join(r['tables'])}`.",
        "",
        f"- Machine: {r['machine']}",
        (
            f"- Wall time of the last invocation: {r['elapsed_s'] / 60:.1f} min"
            if r["elapsed_s"]
            else "- Wall time of the last invocation: not recorded (it was interrupted; its steps are cached)"
        )
        + f"; sum of all step wall times (cached steps included): "
        f"{sum(w or 0 for w in r['wall_s'].values()) / 60:.1f} min",
        f"- Data: SAC (stable-baselines3) for {p.sac_steps:,} env steps per task on "
        f"{', '.join(p.pretrain_tasks)}; pre-training on the first 50% of each buffer (sub-optimal, "
        "no reward, no task id).",
        f"- Pre-training: `{p.train_command} --config_path={p.config_path}`, {p.pretrain_steps:,} steps "
        + (
            f"multi-task, {p.single_task_steps:,} steps single-task"
            if getattr(p, "single_task_planners", True)  # results.json of an earlier version: it had them
            else "multi-task (no single-task planners in this preset)"
        )
        + f", batch {p.batch_size}.",
        f"- Fine-tuning: `lerobot-sodp-finetune`, {p.ft_iterations} iterations x {p.n_envs} envs x 500 = "
        f"{p.ft_env_steps:,} env steps per run, seeds {seeds_txt}; "
        + (
            (
                f"SAC from scratch gets the same {sac_steps:,} env steps, seeds "
                if sac_steps == p.ft_env_steps
                else f"SAC from scratch gets {sac_steps:,} env steps (the fine-tune starts from a planner "
                f"pre-trained on the first half of such runs), seeds "
            )
            + f"{', '.join(map(str, p.baseline_seeds))}"
            + (
                f" (its seed-{p.collect_seed} run is the data run itself: same seed and budget)."
                if sac_steps == p.sac_steps and p.collect_seed in p.baseline_seeds
                else "."
            )
            if p.baseline_seeds
            else "no SAC-from-scratch baseline in this preset."
        ),
        *(
            [
                "- Budget: every fine-tune env step counts, the target-buffer seeding rollouts included, so "
                "every arm interacts with the env equally often"
                + (
                    f"; the fine-tuned chain has {p.ft_ddim_steps} DDIM steps (`--finetune.ddim_steps`), and "
                    "the pre-trained planner is scored at its own steps and at those."
                    if getattr(p, "ft_ddim_steps", None)
                    else "."
                )
            ]
            if getattr(p, "seeding_in_budget", False)
            else []
        ),
        f"- Success: `lerobot-eval` (deterministic DDIM), {p.eval_episodes} episodes per checkpoint and "
        f"task, seeds from {p.eval_seed}; SAC: its mean action, same episode count and seeds. Cells: mean ± "
        "sample std over seeds, in %.",
        *(
            [
                f"- Ledger: `{r['ledger']['path']}`, {r['ledger']['entries']} finished steps, "
                f"{r['ledger']['mb']:.1f} MB committed (the multi-task planner and its pre-training data "
                "included): a fresh clone continues this run from it."
            ]
            if r.get("ledger")
            else []
        ),
        "",
    ]
    failed = [n for n, s in r["status"].items() if s in ("failed", "skipped")]
    if failed:
        lines += [
            f"**Incomplete**: {len(failed)} step(s) failed or were skipped: {', '.join(failed[:20])}.",
            "",
        ]
    return lines


def _data(r: dict, p: SimpleNamespace) -> list[str]:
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
    return NAMES[key]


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
        rows.append([_name(key, p), *cells, _mean_over_tasks(nums, tasks)])
    lines = [
        "## Main table: success (%) on the fine-tune tasks",
        "",
        md_table(["method", *tasks, "mean"], rows),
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


def _costs(r: dict, p: SimpleNamespace) -> list[str]:
    costs = r["costs"]
    rows = [
        [f"pre-training `{c['planner']}`", f"{c['gradient_steps']:,} gradient steps", "-",
         _minutes(c["wall_s"])]
        for c in costs["pretrain"]
    ]  # fmt: skip
    for c in costs["finetune"]:
        if c["env_steps"] is None:
            rows.append([NAMES[c["method"]], "-", "-", "-"])
        else:
            rows.append([NAMES[c["method"]], f"{c['env_steps']:,.0f}", f"{c['seed_env_steps']:,.0f}",
                         f"{c['wall_s'] / 60:.1f}"])  # fmt: skip
    rows.append([_name("sac", p), f"{costs['sac']['env_steps']:,}", "-", _minutes(costs["sac"]["wall_s"])])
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
        f"Up to {p.parallel} fine-tune, SAC or evaluation runs ran side by side (one core each); "
        f"{p.train_command} took {p.train_slots} cores. Wall times are per run, so they include that "
        "sharing.",
        "",
    ]


def _orderings(r: dict) -> list[str]:
    verdicts = r["verdicts"]
    lines = ["## Does the paper's ordering hold here?", ""]
    lines += [f"- {v['text']}" for v in verdicts]
    measured = [v for v in verdicts if v["holds"] is not None]
    agree = [v["claim"] for v in measured if v["holds"]]
    disagree = [v["claim"] for v in measured if not v["holds"]]
    noisy = [v["claim"] for v in measured if v["within_noise"]]
    lines += [
        "",
        f"In short: {len(agree)} of {len(measured)} measured orderings agree with the paper"
        + (f" ({'; '.join(agree)})" if agree else "")
        + (f"; these do not: {'; '.join(disagree)}" if disagree else "")
        + "."
        + (f" Within noise at this scale: {'; '.join(noisy)}." if noisy else ""),
        "",
        "Multi- vs single-task is compared twice on the fine-tune tasks: between the pre-trained planners, "
        "and after SODP fine-tuning of each (same budget and seeds); the transfer table, when run, compares "
        "them after fine-tuning on unseen tasks.",
        "",
    ]
    return lines


def _forgetting(data: dict, p: SimpleNamespace) -> list[str]:
    header = ["fine-tuned on", "other tasks, pre-trained", *(f"other tasks after `{v}`" for v in p.variants)]
    rows = []
    for task, runs in data.items():
        others = [t for t in p.pretrain_tasks if t != task]
        before = runs["pretrained"]
        row = [task, f"{np.mean(before):.1f}" if len(before) == len(others) and before else "-"]
        rows.append(row + [fmt_cell(runs[variant]) for variant in p.variants])
    return [
        "## Forgetting: success (%) on the other pre-training tasks",
        "",
        "Mean success over the pre-training tasks a model was *not* fine-tuned on, before (the multi-task "
        "planner) and after fine-tuning on the row's task (mean ± std over seeds).",
        "",
        md_table(header, rows),
        "",
    ]


def _quality(data: dict, p: SimpleNamespace) -> list[str]:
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
            + [_percent(pre[t]) for t in tasks]
            + [fmt_cell(ft.get(t)) for t in tasks]
        )
    header = (
        ["data", "size, episode success"] + [f"{t} pre-trained" for t in tasks] + [f"{t} SODP" for t in tasks]
    )
    return ["## Data quality: which part of the SAC buffers the planner is pre-trained on", "",
            md_table(header, rows), ""]  # fmt: skip


def _lambda(data: dict, p: SimpleNamespace) -> list[str]:
    rows = [[lam, fmt_cell(vals)] for lam, vals in data["success"].items()]
    return [
        f"## Lambda (BC weight) sensitivity on {data['task']}",
        "",
        md_table(["lambda", "success (%)"], rows),
        "",
    ]


def _transfer(data: dict, p: SimpleNamespace) -> list[str]:
    tasks = list(p.transfer_tasks)
    rows = []
    for label in ("multi", f"single-{p.finetune_tasks[0]}"):
        zero, ft = data[label]["zero_shot"], data[label]["finetuned_bc"]
        name = "multi-task planner" if label == "multi" else f"single-task planner ({p.finetune_tasks[0]})"
        rows.append([f"{name}, zero-shot"] + [_percent(zero[t]) for t in tasks])
        rows.append([f"{name} + SODP fine-tune"] + [fmt_cell(ft.get(t)) for t in tasks])
    return [
        "## Transfer to tasks outside the pre-training data",
        "",
        md_table(["planner"] + tasks, rows),
        "",
        f"- {data['verdict']['text']}",
        "",
    ]


def _adroit(data: dict, p: SimpleNamespace) -> list[str]:
    tasks = list(p.adroit_tasks)
    pre, ft = data["pretrained"], data["finetuned_bc"]
    rows = [
        [name] + [fmt_cell(nums.get(t)) for t in tasks] + [_mean_over_tasks(nums, tasks)]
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


def _multitask(data: dict, p: SimpleNamespace) -> list[str]:
    tasks, held = data["tasks"], data["heldout"]
    n = len(tasks)
    pre = {t: [v] for t, v in data["pretrained"].items() if v is not None}
    rows = [
        [NAMES["pretrained_multi"], *(fmt_cell(pre.get(t)) for t in tasks), _mean_over_tasks(pre, tasks)],
        [f"{n} per-task copies (`reg=bc`, {p.ft_env_steps:,} env steps each)",
         *(fmt_cell(data["copies"].get(t)) for t in tasks), _mean_over_tasks(data["copies"], tasks)],
        [f"one planner on all {n} tasks (`--env.task={','.join(tasks)}`, {n * p.ft_env_steps:,} env steps)",
         *(fmt_cell(data["one"].get(t)) for t in tasks), _mean_over_tasks(data["one"], tasks)],
    ]  # fmt: skip
    lines = [
        "## One planner fine-tuned on several tasks at once vs per-task copies",
        "",
        f"Success (%) from lerobot-eval ({p.eval_episodes} episodes per task) after fine-tuning the "
        f"multi-task planner: a separate copy per task, or one run over all {n} tasks with the same total "
        f"env-step budget ({p.ft_iterations * n} iterations of {p.n_envs} envs, each task on "
        f"{p.n_envs // n} of them per iteration; per-task target buffers, advantages standardised per "
        "task, no task id). "
        f"Mean ± std over seeds {', '.join(map(str, p.seeds))}.",
        "",
        md_table(["model", *tasks, "mean"], rows),
        "",
    ]
    within = data.get("within_5")
    if within:
        verdict = "holds" if within["holds"] else "does not hold"
        lines += [
            f"- **Goal: the one planner within {within['margin']:g} points of the copies' mean, or above: "
            f"{verdict}** ({within['diff']:+.1f} points on the mean over {len(within['tasks'])} task(s); "
            f"2 standard errors = {within['two_se']:.1f} points).",
        ]
    lines += [f"- {data['verdict']['text']}", ""]
    seeding = data.get("seed_env_steps")
    if seeding and seeding["one"] and seeding["copies"]:
        budget = "inside" if getattr(p, "seeding_in_budget", False) else "not in"
        lines += [
            f"Target-buffer seeding (rollouts of the pre-trained planner before fine-tuning, {budget} the "
            "budget; it goes on while a task's buffer is empty, up to `max_init_episodes` per task): "
            f"{np.mean(seeding['one']):,.0f} env steps per multi-task run, {np.mean(seeding['copies']):,.0f} "
            f"per copy ({n * np.mean(seeding['copies']):,.0f} for {n} copies).",
            "",
        ]
    walls = data["wall_s"]
    if walls["one"] and walls["copies"]:
        lines += [
            f"Wall time per seed: one multi-task run {np.mean(walls['one']) / 60:.1f} min; {n} per-task runs "
            f"{n * np.mean(walls['copies']) / 60:.1f} min together (runs two at a time on 2 cores).",
            "",
        ]
    if held:
        f = data["forgetting"]
        before = [v for v in f["pretrained"].values() if v is not None]
        copies = [v for vals in f["copies"].values() for v in vals]
        before_cell = f"{np.mean(before):.1f}" if len(before) == len(held) else "-"
        rows = [
            ["pre-trained (before fine-tuning)", before_cell],
            [f"per-task copies (mean over the {n} copies and seeds)", fmt_cell(copies)],
            ["one multi-task planner (mean over seeds)", fmt_cell(f["one"])],
        ]  # fmt: skip
        lines += [
            f"Forgetting: mean success (%) on the held-out pre-training tasks ({', '.join(held)}), which no "
            "run fine-tunes on:",
            "",
            md_table(["model", "held-out tasks"], rows),
            "",
        ]
    lines += ["![learning_curve_multitask](learning_curve_multitask.png)", ""]
    return lines


# in the report's order
EXTRA_SECTIONS = {
    "forgetting": _forgetting,
    "quality": _quality,
    "lambda": _lambda,
    "transfer": _transfer,
    "adroit": _adroit,
    "multitask": _multitask,
}


def _curves_and_steps(r: dict, p: SimpleNamespace) -> list[str]:
    lines = ["## Learning curves", ""]
    lines += [f"![learning_curve_{t}](learning_curve_{t}.png)" for t in figure_tasks(r)] or [
        "(no finished fine-tune runs)"
    ]
    stages = [
        [s["kind"], str(s["steps"]), str(s["finished"]), f"{s['wall_s'] / 60:.1f}"] for s in r["stages"]
    ]
    lines += [
        "",
        "Each point is the fine-tuner's deterministic evaluation "
        f"({p.ft_eval_episodes} episodes every {p.ft_eval_freq} iterations), mean over seeds "
        "(band: min-max); the point at 0 is the pre-trained planner's lerobot-eval success, the star SAC's "
        "final success.",
        "",
        f"Per-run metrics (one row per iteration): `metrics/` ({len(r['metrics_csv'])} CSV files, named by "
        "step).",
        "",
        "## Steps",
        "",
        md_table(["stage", "steps", "finished", "sum of wall min"], stages),
        "",
        f"Work files (datasets, checkpoints, logs): `{r['work']}` (git-ignored); each step's command "
        "is in `steps/<name>/cmd.txt`, its log in `log.txt`.",
        "",
    ]
    return lines


def render_report(results: dict) -> str:
    """report.md's text from a results.json dict (`results.collect_results`)."""
    p = SimpleNamespace(**results["settings"])
    lines = _header(results, p) + _data(results, p) + _main_table(results, p) + _costs(results, p)
    lines += _orderings(results)
    for name, section in EXTRA_SECTIONS.items():
        if name in results["extra"]:
            lines += section(results["extra"][name], p)
    lines += _curves_and_steps(results, p)
    return "\n".join(lines)
