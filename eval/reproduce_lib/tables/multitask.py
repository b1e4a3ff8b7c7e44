"""One planner fine-tuned on all fine-tune tasks at once against a per-task copy each (the main table's
`bc` runs: same env steps per task, same seeds), on the fine-tune tasks and on the held-out pre-training
tasks (forgetting)."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np

from eval.reproduce_lib.figures import aligned, success_figure
from eval.reproduce_lib.markdown import fmt_cell, md_table, mean_over_tasks
from eval.reproduce_lib.outputs import finetune_numbers, last_metrics_row, metrics_csv, run_curve, wall
from eval.reproduce_lib.plan import CKPT, Plan, Planner
from eval.reproduce_lib.presets import EPISODE_LENGTH, Preset
from eval.reproduce_lib.steps import Step
from eval.reproduce_lib.tables.base import Table
from eval.reproduce_lib.tables.main import NAMES
from eval.reproduce_lib.verdicts import Numbers, Verdict, compare
from eval.runs import BIN
from lerobot_sodp.finetune.metrics import read_metrics


def heldout_tasks(preset: Preset) -> tuple[str, ...]:
    """Pre-training tasks that are not fine-tuned on: where forgetting is measured."""
    return tuple(t for t in preset.pretrain_tasks if t not in preset.finetune_tasks)


# ---------------------------------------------------------------- steps
def add_steps(plan: Plan) -> None:
    """Per seed the multi-task run, scored on the fine-tune and the held-out tasks; each per-task copy
    scored on the held-out tasks too."""
    p = plan.preset
    multi = plan.planners["multi"]
    held_out = heldout_tasks(p)
    for seed in p.seeds if p.multitask_seeds is None else p.multitask_seeds:
        run = finetune_multi(plan, multi, tuple(p.finetune_tasks), seed)
        plan.evaluate(run, plan.ft_ckpt(run), tuple(p.finetune_tasks), "ft")
        if held_out:
            plan.evaluate(run, plan.ft_ckpt(run), held_out, "heldout")
    for s in plan.find(kind="finetune", planner="multi", variant="bc"):
        if held_out and s.meta["task"] in p.finetune_tasks:
            plan.evaluate(s.name, plan.ft_ckpt(s.name), held_out, "heldout")


def multi_envs(preset: Preset, n_tasks: int) -> int:
    """Envs of the multi-task run: the preset's, or one per task (the fine-tuner runs every task in every
    iteration)."""
    return max(preset.n_envs, n_tasks)


def finetune_multi(plan: Plan, planner: Planner, tasks: tuple[str, ...], seed: int) -> str:
    """One SODP (`reg=bc`) run over all `tasks` at once, with the env-step budget of len(tasks) per-task
    runs (the same number of iterations per task; each iteration gives every task n_envs / len(tasks)
    envs)."""
    p = plan.preset
    name = f"ftmt_{'+'.join(tasks)}_{planner.label}_bc_seed{seed}"
    n_envs = multi_envs(p, len(tasks))
    budget = len(tasks) * p.ft_env_steps - n_envs * EPISODE_LENGTH // 8  # see ft_total_env_steps_flag
    flags = [f"--finetune.n_init_episodes={p.ft_n_init_episodes}"] if p.ft_n_init_episodes else []
    if p.ft_ddim_steps is not None:
        flags.append(f"--finetune.ddim_steps={p.ft_ddim_steps}")
    cmd = [
        str(BIN / "lerobot-sodp-finetune"),
        f"--policy.path={planner.ckpt}",
        f"--env.type={planner.env_type}",
        f"--env.task={','.join(tasks)}",
        f"--finetune.n_envs={n_envs}",
        f"--finetune.total_env_steps={budget}",
        "--finetune.reg=bc",
        *flags,
        f"--finetune.n_eval_episodes={p.ft_eval_episodes}",
        f"--finetune.eval_freq={p.ft_eval_freq * len(tasks)}",
        f"--finetune.torch_threads={p.torch_threads}",
        f"--policy.device={p.device}",
        f"--seed={seed}",
        f"--output_dir={plan.out(name)}",
        *p.extra_finetune_args,
    ]
    meta = {"kind": "finetune_multi", "tasks": tasks, "planner": planner.label, "seed": seed}
    outputs = plan.finetune_outputs()
    # the run costs as much as all per-task runs together: its checkpoint is committed with the ledger, so
    # an evaluation left for a later machine does not mean running it again
    outputs["keep"] = (*outputs["keep"], CKPT)
    return plan.add(Step(name, cmd, deps=(planner.step,), env=plan.env(), meta=meta, **outputs))


# ---------------------------------------------------------------- results
def collect(plan: Plan) -> dict:
    p = plan.preset
    tasks, held = list(p.finetune_tasks), list(heldout_tasks(p))
    multi = plan.planners["multi"]
    copies = {t: v for t, v in finetune_numbers(plan, planner="multi", variant="bc").items() if t in tasks}
    copy_runs = [
        s for s in plan.find(kind="finetune", planner="multi", variant="bc") if s.meta["task"] in tasks
    ]
    runs = plan.find(kind="finetune_multi")
    one: Numbers = {}
    for s in runs:
        for t in tasks:
            v = plan.success(s.name, t)
            if v is not None:
                one.setdefault(t, []).append(v)

    def held_mean(step: str) -> float | None:
        vals = [plan.success(step, t) for t in held]
        return float(np.mean(vals)) if held and all(v is not None for v in vals) else None

    pretrained_held = {t: plan.success(multi.step, t) for t in held}
    copies_held: dict[str, list[float]] = {}  # fine-tuned-on task -> per seed, mean over held-out tasks
    for s in copy_runs:
        if (v := held_mean(s.name)) is not None:
            copies_held.setdefault(s.meta["task"], []).append(v)
    one_held = [v for s in runs if (v := held_mean(s.name)) is not None]
    walls = {
        "one": [w for s in runs if (w := wall(plan, s.name))],
        "copies": [w for s in copy_runs if (w := wall(plan, s.name))],
    }
    verdict = compare("one multi-task planner > per-task copies", one, copies, p.eval_episodes)
    return {
        "tasks": tasks,
        "heldout": held,
        "pretrained": {t: plan.success(multi.step, t) for t in tasks},
        "copies": copies,
        "one": one,
        "verdict": verdict.to_json(),
        "within_5": _within(verdict, 5.0),
        "forgetting": {"pretrained": pretrained_held, "copies": copies_held, "one": one_held},
        "wall_s": walls,
        "seed_env_steps": {
            "one": [v for s in runs if (v := _seed_env_steps(plan, s.name)) is not None],
            "copies": [v for s in copy_runs if (v := _seed_env_steps(plan, s.name)) is not None],
        },
        "curves": {
            t: [_task_curve(plan, s.name, t, len(tasks)) for s in runs if metrics_csv(plan, s.name)]
            for t in tasks
        },
        "copy_curves": {
            t: [c for s in copy_runs if s.meta["task"] == t and (c := run_curve(plan, s.name)) is not None]
            for t in tasks
        },
    }


def _within(verdict: Verdict, margin: float) -> dict | None:
    """The goal "within `margin` points or above" on `compare`'s mean-over-tasks difference (one - copies)
    and its 2-standard-error bound; None where nothing was measured."""
    if verdict.diff is None:
        return None
    return {"tasks": list(verdict.tasks), "diff": verdict.diff, "two_se": verdict.two_se, "margin": margin,
            "holds": verdict.diff >= -margin}  # fmt: skip


def _seed_env_steps(plan: Plan, name: str) -> int | None:
    """Env steps a finished fine-tune run spent seeding its target buffer (its last metrics row)."""
    row = last_metrics_row(plan, name)
    return int(row["seed_env_steps"] or 0) if row else None


def _task_curve(plan: Plan, name: str, task: str, n_tasks: int) -> list[tuple[float, float]]:
    """(env steps per task, eval success in %) of one task in a multi-task run's metrics.csv."""
    column = f"eval_success_rate/{task}" if n_tasks > 1 else "eval_success_rate"  # one task: no own column
    rows = read_metrics(plan.out(name) / "metrics.csv")
    return [(float(r["env_steps"]) / n_tasks, 100.0 * float(r[column])) for r in rows if r.get(column)]


# ---------------------------------------------------------------- rendering
def render(data: dict, p: SimpleNamespace) -> list[str]:
    tasks, held = data["tasks"], data["heldout"]
    n = len(tasks)
    pre = {t: [v] for t, v in data["pretrained"].items() if v is not None}
    rows = [
        [NAMES["pretrained_multi"], *(fmt_cell(pre.get(t)) for t in tasks), mean_over_tasks(pre, tasks)],
        [f"{n} per-task copies (`reg=bc`, {p.ft_env_steps:,} env steps each)",
         *(fmt_cell(data["copies"].get(t)) for t in tasks), mean_over_tasks(data["copies"], tasks)],
        [f"one planner on all {n} tasks (`--env.task={','.join(tasks)}`, {n * p.ft_env_steps:,} env steps)",
         *(fmt_cell(data["one"].get(t)) for t in tasks), mean_over_tasks(data["one"], tasks)],
    ]  # fmt: skip
    envs = multi_envs(p, n)
    own = tuple(getattr(p, "multitask_seeds", None) or p.seeds)
    one_planner_seeds = (
        "" if own == tuple(p.seeds) else f" (the one planner: seed {', '.join(map(str, own))})"
    )
    lines = [
        "## One planner fine-tuned on several tasks at once vs per-task copies",
        "",
        f"Success (%) from lerobot-eval ({p.eval_episodes} episodes per task) after fine-tuning the "
        f"multi-task planner: a separate copy per task, or one run over all {n} tasks with the same total "
        f"env-step budget ({n * p.ft_env_steps // (envs * EPISODE_LENGTH)} iterations of {envs} envs, each "
        f"task on {envs // n} of them per iteration; per-task target buffers, advantages standardised per "
        "task, no task id). "
        f"Mean ± std over seeds {', '.join(map(str, p.seeds))}{one_planner_seeds}.",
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


def plot(data: dict, out_dir: Path) -> list[Path]:
    """learning_curve_multitask.png: each task's eval success in the one multi-task run vs its per-task copy,
    against env steps per task, mean over seeds (none before a run has a curve)."""
    if not any(c for curves in data["curves"].values() for c in curves):
        return []
    path = Path(out_dir) / "learning_curve_multitask.png"
    title = "one multi-task fine-tune vs per-task copies (deterministic DDIM evaluation)"
    legend = {"fontsize": 7, "loc": "best"}
    with success_figure(
        path, title, "fine-tune environment steps per task", size=(7, 4.5), legend=legend
    ) as ax:
        for task in data["tasks"]:
            color = None
            for key, style, what in (
                ("copy_curves", "o-", "per-task copy"),
                ("curves", "s--", "one planner"),
            ):
                curves = [c for c in data[key][task] if c]
                if not curves:
                    continue
                xs, ys = aligned(curves)
                line = ax.plot(xs, ys.mean(0), style, color=color, label=f"{task}: {what}", alpha=0.85)[0]
                color = line.get_color()
    return [path]


TABLE = Table("multitask", add_steps=add_steps, collect=collect, render=render, figures=plot)
