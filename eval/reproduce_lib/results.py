"""Collecting: the finished steps' outputs read into one plain, JSON-able dict, written as `results.json`.

This is the only part of the report that reads the steps' files (eval_info.json, metrics.csv, done.json, the
SAC buffers); the dict holds everything report.md shows, so the report can be rendered again, and tested,
from results.json alone (a fresh clone has no work folder: it is git-ignored). A number whose step did not
finish is missing (None, or left out of its table), and reads "-" in the report.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import platform
from pathlib import Path

import numpy as np
from reproduce_lib.ledger import size_bytes
from reproduce_lib.plan import (
    ADROIT_CONFIG,
    ADROIT_SELECT,
    BUFFER_STATS,
    MAIN_SELECT,
    NEAR_OPTIMAL,
    REPO_ROOT,
    Plan,
    _lam,
    heldout_tasks,
)
from reproduce_lib.steps import read_done
from reproduce_lib.verdicts import Numbers, Verdict, compare, ordering_verdicts

from lerobot_sodp.finetune.metrics import read_metrics

RESULTS = "results.json"
# 2: results.json holds everything the report shows (1, unnumbered: the main table, verdicts and extra data)
VERSION = 3  # 3: no_op cells are [no-op runs, finished runs]
STAGES = ("sac", "data", "pretrain", "finetune", "finetune_multi", "eval")


# ---------------------------------------------------------------- reading step outputs
def eval_curve(rows: list[dict]) -> list[tuple[float, float]]:
    """(env steps, deterministic eval success in %) of a fine-tune run's metrics.csv rows."""
    return [
        (float(r["env_steps"]), 100.0 * float(r["eval_success_rate"])) for r in rows if r["eval_success_rate"]
    ]


def buffer_stats(path: Path, select: str) -> dict | None:
    """Episodes, transitions and episode success share of one SAC buffer under a --select."""
    from lerobot_sodp.data.sources.select import select_episodes

    if not path.exists():
        return None
    with np.load(path) as z:
        dones, success = z["dones"].astype(bool), z["success"].astype(bool)
    ends = np.flatnonzero(dones) + 1
    if len(ends) == 0 or ends[-1] < len(dones) - 1:
        ends = np.append(ends, len(dones))
    starts = np.concatenate(([0], ends[:-1]))
    lengths = (ends - starts).tolist()
    idx = select_episodes(lengths, select)
    wins = [bool(success[starts[i] : ends[i]].any()) for i in idx]
    return {
        "episodes": len(idx),
        "transitions": int(sum(lengths[i] for i in idx)),
        "success_share": 100.0 * float(np.mean(wins)) if wins else float("nan"),
    }


def halves_stats(buffer: Path) -> dict[str, dict | None]:
    """buffer_stats of the whole buffer, its first (pre-training) and its last (near-optimal) half."""
    return {sel: buffer_stats(buffer, sel) for sel in ("all", MAIN_SELECT, NEAR_OPTIMAL)}


def _shown(path: Path) -> str:
    """A path relative to the repository when it is inside it (the report is committed)."""
    try:
        return str(Path(path).resolve().relative_to(REPO_ROOT))
    except ValueError:
        return str(path)


def _wall(plan: Plan, name: str) -> float | None:
    done = read_done(plan.work, name)
    return done["wall_s"] if done else None


def _metrics_csv(plan: Plan, name: str) -> Path | None:
    """The metrics.csv of a finished fine-tune run (None: not finished)."""
    path = plan.out(name) / "metrics.csv"
    return path if read_done(plan.work, name) and path.exists() else None


def regulariser_updates(plan: Plan, name: str) -> int | None:
    """Minibatch steps of a finished fine-tune run that applied its regulariser (None: not finished)."""
    path = _metrics_csv(plan, name)
    if path is None:
        return None
    return sum(int(r.get("reg_updates") or 0) for r in read_metrics(path) if r["phase"] == "train")


def finetune_numbers(plan: Plan, **meta) -> Numbers:
    """task -> lerobot-eval success of each seed's fine-tuned checkpoint matching `meta`. A BC-only run
    whose regulariser never applied (empty target buffer: no success to imitate) trained nothing: it is a
    no-op, not a number, and is left out (`no_op_tasks`)."""
    out: Numbers = {}
    for s in plan.find(kind="finetune", **meta):
        if s.meta["variant"] == "bc_only" and regulariser_updates(plan, s.name) == 0:
            continue
        value = plan.success(s.name, s.meta["task"])
        if value is not None:
            out.setdefault(s.meta["task"], []).append(value)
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


def main_numbers(plan: Plan) -> dict[str, Numbers]:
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
    table["sac"] = {}
    for s in plan.find(kind="sac", steps=p.baseline_sac_steps):
        if s.meta["task"] in p.finetune_tasks and s.meta["seed"] in p.baseline_seeds:
            v = plan.success(s.name, s.meta["task"])
            if v is not None:
                table["sac"].setdefault(s.meta["task"], []).append(v)
    return table


def machine() -> str:
    import torch

    cpu = platform.processor() or platform.machine()
    return (
        f"{platform.platform()}, {cpu}, {os.cpu_count()} CPU cores, Python {platform.python_version()}, "
        f"torch {torch.__version__}"
        + (f", GPU {torch.cuda.get_device_name(0)}" if torch.cuda.is_available() else "")
    )


def _mean(values: list[float]) -> float | None:
    return float(np.mean(values)) if values else None


def _ft_cost(plan: Plan, planners: tuple[str, ...], **meta) -> dict[str, float | None]:
    """Mean fine-tune env steps, seeding env steps and wall seconds per run of `planners` matching `meta`
    (all None when no run finished)."""
    steps, seeding, walls = [], [], []
    found = [s for label in planners for s in plan.find(kind="finetune", planner=label, **meta)]
    for s in found:
        if s.meta["task"] not in plan.preset.finetune_tasks:
            continue
        csv_path = _metrics_csv(plan, s.name)
        if csv_path is not None:
            rows = read_metrics(csv_path)
            if rows:
                steps.append(float(rows[-1]["env_steps"]))
                seeding.append(float(rows[-1]["seed_env_steps"]))
            walls.append(_wall(plan, s.name))
    if not steps:
        return {"env_steps": None, "seed_env_steps": None, "wall_s": None}
    return {"env_steps": _mean(steps), "seed_env_steps": _mean(seeding), "wall_s": _mean(walls)}


# ---------------------------------------------------------------- the report's sections as data
def _settings(plan: Plan) -> dict:
    """The preset's values (and the fixed data selections) the report's text quotes."""
    p = plan.preset
    return {
        **dataclasses.asdict(p),
        "ft_env_steps": p.ft_env_steps,
        "baseline_sac_steps": p.baseline_sac_steps,
        "baseline_seeds": list(p.baseline_seeds),
        "lambda_on": p.lambda_on,
        "main_select": MAIN_SELECT,
        "near_optimal": NEAR_OPTIMAL,
        "adroit_select": ADROIT_SELECT,
        "adroit_config": ADROIT_CONFIG,
        # every fine-tune env step counts in the budget, seeding included (the cost table says so)
        "seeding_in_budget": True,
    }


def _data(plan: Plan) -> dict[str, dict | None]:
    """task -> buffer stats of the whole buffer and its two halves (None: the buffer is missing)."""
    out: dict[str, dict | None] = {}
    for t in plan.preset.pretrain_tasks:
        buf = plan.sac_buffer(t)
        kept = buf.parent / Path(BUFFER_STATS).name  # written when the step finished; the buffer is not kept
        stats = json.loads(kept.read_text()) if not buf.exists() and kept.exists() else halves_stats(buf)
        out[t] = None if stats["all"] is None else stats
    return out


def _costs(plan: Plan) -> dict:
    p = plan.preset
    tasks = list(p.finetune_tasks)
    pretrain = []
    for label in ("multi", *(f"single-{t}" for t in tasks)):
        planner = plan.planners.get(label)
        if planner:
            wall = _wall(plan, planner.step)
            pretrain.append({"planner": label, "gradient_steps": planner.steps, "wall_s": wall})
    finetune = [{"method": v, **_ft_cost(plan, ("multi",), variant=v)} for v in p.variants]
    if p.single_task_finetune:
        planners = tuple(f"single-{t}" for t in tasks)
        finetune.append({"method": "single_bc", **_ft_cost(plan, planners, variant="bc")})
    sac_walls = [
        _wall(plan, s.name)
        for s in plan.find(kind="sac", steps=p.baseline_sac_steps)
        if s.meta["task"] in tasks
    ]
    sac = {"env_steps": p.baseline_sac_steps, "wall_s": _mean([w for w in sac_walls if w])}
    return {"pretrain": pretrain, "finetune": finetune, "sac": sac}


def _curves(plan: Plan) -> dict[str, dict[str, list[list[tuple[float, float]]]]]:
    """task -> variant -> the eval curve of each finished multi-task fine-tune run (learning curves)."""
    p = plan.preset
    out: dict[str, dict[str, list[list[tuple[float, float]]]]] = {}
    for task in p.finetune_tasks:
        out[task] = {}
        for variant in p.variants:
            runs = plan.find(kind="finetune", planner="multi", variant=variant, task=task)
            paths = [path for s in runs if (path := _metrics_csv(plan, s.name)) is not None]
            out[task][variant] = [eval_curve(read_metrics(path)) for path in paths]
    return out


def _stages(plan: Plan) -> list[dict]:
    """Steps, finished steps and the sum of their wall seconds per stage of the pipeline."""
    rows = []
    for kind in STAGES:
        ss = plan.find(kind=kind)
        finished = sum(1 for s in ss if read_done(plan.work, s.name))
        wall_s = sum(_wall(plan, s.name) or 0 for s in ss)
        rows.append({"kind": kind, "steps": len(ss), "finished": finished, "wall_s": wall_s})
    return rows


def metrics_to_copy(plan: Plan) -> list[str]:
    """Fine-tune steps (single- and multi-task) whose metrics.csv is copied beside the report."""
    runs = [*plan.find(kind="finetune"), *plan.find(kind="finetune_multi")]
    return [s.name for s in runs if _metrics_csv(plan, s.name) is not None]


# ---------------------------------------------------------------- optional tables
def _forgetting(plan: Plan) -> dict:
    p = plan.preset
    multi = plan.planners["multi"]
    data = {}
    for task in p.finetune_tasks:
        others = [t for t in p.pretrain_tasks if t != task]
        before = [plan.success(multi.step, t) for t in others]
        data[task] = {"pretrained": [b for b in before if b is not None]}
        for variant in p.variants:
            per_seed = []
            for s in plan.find(kind="finetune", planner="multi", variant=variant, task=task):
                vals = [plan.success(s.name, t) for t in others]
                if vals and all(v is not None for v in vals):
                    per_seed.append(float(np.mean(vals)))
            data[task][variant] = per_seed
    return data


def _multitask(plan: Plan) -> dict:
    """One planner fine-tuned on all fine-tune tasks at once vs a per-task copy each (same env steps per
    task, same seeds), on the fine-tune tasks and on the held-out pre-training tasks (forgetting)."""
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
        "one": [w for s in runs if (w := _wall(plan, s.name))],
        "copies": [w for s in copy_runs if (w := _wall(plan, s.name))],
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
            t: [_task_curve(plan, s.name, t, len(tasks)) for s in runs if _metrics_csv(plan, s.name)]
            for t in tasks
        },
        "copy_curves": {
            t: [
                eval_curve(read_metrics(path))
                for s in copy_runs
                if s.meta["task"] == t and (path := _metrics_csv(plan, s.name)) is not None
            ]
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
    path = _metrics_csv(plan, name)
    rows = read_metrics(path) if path else []
    return int(rows[-1]["seed_env_steps"] or 0) if rows else None


def _task_curve(plan: Plan, name: str, task: str, n_tasks: int) -> list[tuple[float, float]]:
    """(env steps per task, eval success in %) of one task in a multi-task run's metrics.csv."""
    column = f"eval_success_rate/{task}" if n_tasks > 1 else "eval_success_rate"  # one task: no own column
    rows = read_metrics(plan.out(name) / "metrics.csv")
    return [(float(r["env_steps"]) / n_tasks, 100.0 * float(r[column])) for r in rows if r.get(column)]


def _quality(plan: Plan) -> dict:
    p = plan.preset
    tasks = list(p.finetune_tasks)
    data = {}
    for sel in (*p.quality_selections, MAIN_SELECT, NEAR_OPTIMAL):
        label = "multi" if sel == MAIN_SELECT else f"multi-{sel.replace(':', '')}"
        planner = plan.planners.get(label)
        if planner is None:
            continue
        pre = {t: plan.success(planner.step, t) for t in tasks}
        runs = finetune_numbers(plan, planner=label, variant="bc")  # "multi" also has the transfer runs
        ft = {t: v for t, v in runs.items() if t in tasks}
        buffers = [buffer_stats(plan.sac_buffer(t), sel) for t in p.pretrain_tasks]
        data[sel] = {"pretrained": pre, "finetuned_bc": ft, "buffers": buffers}
    return data


def _lambda(plan: Plan) -> dict:
    p = plan.preset
    task = p.lambda_on
    data = {}
    for lam in p.lambdas:
        variant = "bc" if lam == 1.0 else f"bc_lam{_lam(lam)}"
        vals = finetune_numbers(plan, planner="multi", variant=variant, task=task).get(task)
        data[_lam(lam)] = vals or []
    return {"task": task, "success": data}


def _transfer(plan: Plan) -> dict:
    p = plan.preset
    tasks = list(p.transfer_tasks)
    data: dict = {}
    source = f"single-{p.finetune_tasks[0]}"
    for label in ("multi", source):
        planner = plan.planners[label]
        zero = {t: plan.success(planner.step, t) for t in tasks}
        runs = finetune_numbers(plan, planner=label, variant="bc")  # also has the main table's tasks
        data[label] = {"zero_shot": zero, "finetuned_bc": {t: v for t, v in runs.items() if t in tasks}}
    data["verdict"] = compare(
        "multi-task > single-task pre-training (after fine-tuning on unseen tasks)",
        data["multi"]["finetuned_bc"],
        data[source]["finetuned_bc"],
        p.eval_episodes,
    ).to_json()
    return data


def _adroit(plan: Plan) -> dict:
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


# in the report's order
EXTRA_TABLES = {
    "forgetting": _forgetting,
    "quality": _quality,
    "lambda": _lambda,
    "transfer": _transfer,
    "adroit": _adroit,
    "multitask": _multitask,
}


# ---------------------------------------------------------------- the whole dict
def collect_results(plan: Plan, status: dict[str, str], elapsed_s: float) -> dict:
    """Everything report.md shows, read from the finished steps of `plan`; `status` is each step's state in
    this invocation and `elapsed_s` its wall time."""
    p = plan.preset
    main = main_numbers(plan)
    singles = ["single_bc"] if p.single_task_finetune else []
    ft_steps_row = ["pretrained_multi_ft_steps"] if p.ft_ddim_steps else []
    return {
        "version": VERSION,
        "preset": p.name,
        "tables": list(plan.tables),
        "generated": datetime.datetime.now(datetime.UTC).isoformat(timespec="minutes"),
        "machine": machine(),
        "elapsed_s": elapsed_s,
        "settings": _settings(plan),
        "data": _data(plan),
        "main": main,
        "main_methods": [
            "pretrained_multi",
            *ft_steps_row,
            "pretrained_single",
            *p.variants,
            *singles,
            "sac",
        ],
        "no_op": {v: no_op_tasks(plan, v) for v in ("bc", "bc_only") if v in p.variants},
        "verdicts": [v.to_json() for v in ordering_verdicts(main, p.eval_episodes)],
        "costs": _costs(plan),
        "extra": {name: collect(plan) for name, collect in EXTRA_TABLES.items() if name in plan.tables},
        "curves": _curves(plan),
        "metrics_csv": metrics_to_copy(plan),
        "stages": _stages(plan),
        "work": _shown(plan.work),
        "status": status,
        "wall_s": {n: _wall(plan, n) for n in plan.steps},
        "ledger": _ledger(plan),
    }


def _ledger(plan: Plan) -> dict | None:
    """Entries and size of the committed ledger beside the work folder (None: no ledger)."""
    root = plan.work.parent / "steps"
    if not root.is_dir():
        return None
    entries = sum(1 for s in plan.steps if (root / s / "done.json").exists())
    return {"path": _shown(root), "entries": entries, "mb": size_bytes(root) / 1e6}


def write_results(results: dict, results_dir: Path) -> Path:
    path = Path(results_dir) / RESULTS
    path.write_text(json.dumps(results, indent=2) + "\n")
    return path


def read_results(results_dir: Path) -> dict:
    """results.json of `results_dir`; refuses one written before it held the whole report."""
    path = Path(results_dir) / RESULTS
    results = json.loads(path.read_text())
    if results.get("version") != VERSION:
        raise ValueError(
            f"{path} is version {results.get('version', 1)}, not {VERSION}: it does not hold the whole "
            "report; rebuild it from the finished steps (their work folder) with --report_only"
        )
    return results
