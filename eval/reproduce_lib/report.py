"""`report.md`, CSV copies, learning curves and the paper-ordering verdicts, from the finished steps' outputs.

Everything here reads files the steps wrote (eval_info.json, metrics.csv, done.json, the SAC buffers); a cell
whose step did not finish reads "-". The ordering verdicts are pure functions of the numbers (tested on
hand-made ones in tests/test_reproduce.py).
"""

from __future__ import annotations

import datetime
import json
import math
import os
import platform
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from reproduce_lib.plan import ADROIT_CONFIG, ADROIT_SELECT, MAIN_SELECT, NEAR_OPTIMAL, REPO_ROOT, Plan, _lam
from reproduce_lib.steps import read_done

from lerobot_sodp.finetune.metrics import read_metrics

NAMES = {
    "pretrained_multi": "pre-trained, multi-task (no fine-tuning)",
    "pretrained_single": "pre-trained, single-task (no fine-tuning)",
    "bc": "SODP: PPO + BC on own successes (`reg=bc`)",
    "none": "PPO only (`reg=none`)",
    "kl": "PPO + KL to pre-trained (`reg=kl`)",
    "pretrain": "PPO + pre-training loss (`reg=pretrain`)",
    "bc_only": "BC only, no PPO (`objective=bc_only`)",
    "single_bc": "SODP from the single-task planner (`reg=bc`)",
    "sac": "SAC from scratch, same env-step budget",
}
# The paper's orderings (SODP.md §4): (claim, better method, worse method)
CLAIMS = (
    ("bc > kl", "bc", "kl"),
    ("bc > pretrain", "bc", "pretrain"),
    ("bc > none", "bc", "none"),
    ("SODP (bc) > BC-only", "bc", "bc_only"),
    ("multi-task > single-task pre-training (before fine-tuning)", "pretrained_multi", "pretrained_single"),
    ("multi-task > single-task pre-training (after SODP fine-tuning)", "bc", "single_bc"),
)

Numbers = dict[str, list[float]]  # task -> values (one per seed), in percent


# ---------------------------------------------------------------- statistics and verdicts
def mean_std(values: list[float]) -> tuple[float, float | None]:
    """Mean and sample std (ddof=1; None for a single value)."""
    arr = np.asarray(values, dtype=float)
    return float(arr.mean()), (float(arr.std(ddof=1)) if len(arr) > 1 else None)


def fmt_cell(values: list[float] | None) -> str:
    if not values:
        return "-"
    m, s = mean_std(values)
    return f"{m:.1f}" if s is None else f"{m:.1f} ± {s:.1f}"


def _se_of_mean(values: list[float], n_episodes: int) -> float:
    """Standard error (points) of a task's mean success: the larger of the seed spread's and the binomial one
    over all evaluation episodes, the latter with (successes + 1) / (episodes + 2) so that 0% and 100% still
    carry the uncertainty of a finite evaluation."""
    m, s = mean_std(values)
    n = max(n_episodes, 1) * len(values)
    p = (m / 100.0 * n + 1) / (n + 2)
    binomial = 100.0 * math.sqrt(p * (1 - p) / n)
    return binomial if s is None else max(s / math.sqrt(len(values)), binomial)


@dataclass
class Verdict:
    claim: str
    holds: bool | None  # None = not measured
    text: str
    diff: float | None = None
    within_noise: bool | None = None
    failing_tasks: tuple[str, ...] = ()


def compare(claim: str, better: Numbers | None, worse: Numbers | None, n_episodes: int) -> Verdict:
    """Does `better` beat `worse` on the mean over the tasks both have? Per task too, with a noise check:
    the difference counts as within noise when it is at most 2 standard errors (see _se_of_mean). A tie
    does not hold."""
    tasks = [t for t in (better or {}) if (worse or {}).get(t) and better.get(t)]
    if not tasks:
        return Verdict(claim, None, f"**{claim}: not measured** (no runs for both sides).")
    a = [mean_std(better[t])[0] for t in tasks]
    b = [mean_std(worse[t])[0] for t in tasks]
    diff = float(np.mean(a) - np.mean(b))
    se = math.sqrt(
        sum(_se_of_mean(better[t], n_episodes) ** 2 + _se_of_mean(worse[t], n_episodes) ** 2 for t in tasks)
    ) / len(tasks)
    noisy = abs(diff) <= 2 * se
    holds = diff > 0
    failing = tuple(t for t, x, y in zip(tasks, a, b) if not x > y)
    per_task = "; ".join(
        f"{t}: {x:.1f} vs {y:.1f} ({'holds' if x > y else 'does not hold'})" for t, x, y in zip(tasks, a, b)
    )
    verdict = "holds" if holds else ("does not hold (a tie)" if diff == 0 else "does not hold")
    noise = (
        f"within noise (|difference| <= 2 standard errors = {2 * se:.1f} points)"
        if noisy
        else f"beyond 2 standard errors ({2 * se:.1f} points)"
    )
    where = f" It fails on {', '.join(failing)}." if failing and holds else ""
    text = (
        f"**{claim}: {verdict}** on the mean over {len(tasks)} task(s): "
        f"{np.mean(a):.1f}% vs {np.mean(b):.1f}% ({diff:+.1f} points, {noise}).{where} Per task: {per_task}."
    )
    return Verdict(claim, holds, text, diff, noisy, failing)


def ordering_verdicts(main: dict[str, Numbers], n_episodes: int) -> list[Verdict]:
    """The paper's orderings checked on the main table's numbers (method -> task -> values in %)."""
    return [compare(claim, main.get(a), main.get(b), n_episodes) for claim, a, b in CLAIMS]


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


def _shown(path: Path) -> str:
    """A path relative to the repository when it is inside it (the report is committed)."""
    try:
        return str(Path(path).resolve().relative_to(REPO_ROOT))
    except ValueError:
        return str(path)


def _wall(plan: Plan, name: str) -> float | None:
    done = read_done(plan.work, name)
    return done["wall_s"] if done else None


def regulariser_updates(plan: Plan, name: str) -> int | None:
    """Minibatch steps of a finished fine-tune run that applied its regulariser (None: not finished)."""
    path = plan.out(name) / "metrics.csv"
    if not (read_done(plan.work, name) and path.exists()):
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


def no_op_tasks(plan: Plan, variant: str) -> dict[str, int]:
    """task -> how many finished runs of `variant` (multi-task planner) never applied their regulariser."""
    out: dict[str, int] = {}
    for s in plan.find(kind="finetune", planner="multi", variant=variant):
        if regulariser_updates(plan, s.name) == 0:
            out[s.meta["task"]] = out.get(s.meta["task"], 0) + 1
    return out


def main_numbers(plan: Plan) -> dict[str, Numbers]:
    p = plan.preset
    multi = plan.planners["multi"]
    table: dict[str, Numbers] = {"pretrained_multi": {}, "pretrained_single": {}}
    for t in p.finetune_tasks:
        v = plan.success(multi.step, t)
        if v is not None:
            table["pretrained_multi"][t] = [v]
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
    for s in plan.find(kind="sac", steps=p.ft_env_steps):
        if s.meta["task"] in p.finetune_tasks and s.meta["seed"] in p.baseline_seeds:
            v = plan.success(s.name, s.meta["task"])
            if v is not None:
                table["sac"].setdefault(s.meta["task"], []).append(v)
    return table


# ---------------------------------------------------------------- markdown pieces
def md_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _mean_over_tasks(numbers: Numbers, tasks) -> str:
    means = [mean_std(numbers[t])[0] for t in tasks if numbers.get(t)]
    return f"{np.mean(means):.1f}" if len(means) == len(tasks) and means else "-"


def machine() -> str:
    import torch

    cpu = platform.processor() or platform.machine()
    return (
        f"{platform.platform()}, {cpu}, {os.cpu_count()} CPU cores, Python {platform.python_version()}, "
        f"torch {torch.__version__}"
        + (f", GPU {torch.cuda.get_device_name(0)}" if torch.cuda.is_available() else "")
    )


def _ft_cost(plan: Plan, planners: tuple[str, ...], **meta) -> tuple[str, str, str]:
    """Mean fine-tune env steps, seeding env steps and wall minutes per run of `planners` matching `meta`."""
    steps, seeding, walls = [], [], []
    found = [s for label in planners for s in plan.find(kind="finetune", planner=label, **meta)]
    for s in found:
        if s.meta["task"] not in plan.preset.finetune_tasks:
            continue
        csv_path = plan.out(s.name) / "metrics.csv"
        if read_done(plan.work, s.name) and csv_path.exists():
            rows = read_metrics(csv_path)
            if rows:
                steps.append(float(rows[-1]["env_steps"]))
                seeding.append(float(rows[-1]["seed_env_steps"]))
            walls.append(_wall(plan, s.name))
    if not steps:
        return "-", "-", "-"
    return f"{np.mean(steps):,.0f}", f"{np.mean(seeding):,.0f}", f"{np.mean(walls) / 60:.1f}"


def plot_curves(plan: Plan, out_dir: Path, main: dict[str, Numbers]) -> list[Path]:
    """One PNG per fine-tune task: deterministic eval success vs env steps, mean over seeds, per variant."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = plan.preset
    paths = []
    for task in p.finetune_tasks:
        fig, ax = plt.subplots(figsize=(6.5, 4.2))
        drew = False
        for variant in p.variants:
            curves = []
            for s in plan.find(kind="finetune", planner="multi", variant=variant, task=task):
                csv_path = plan.out(s.name) / "metrics.csv"
                if read_done(plan.work, s.name) and csv_path.exists():
                    curves.append(eval_curve(read_metrics(csv_path)))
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
            drew = True
        sac = main["sac"].get(task)
        if sac:
            ax.plot([p.ft_env_steps], [np.mean(sac)], "k*", markersize=12, label="SAC from scratch (final)")
        single = main["pretrained_single"].get(task)
        if single:
            ax.plot([0], single, "s", color="gray", label="pre-trained single-task")
        if not drew and not sac:
            plt.close(fig)
            continue
        ax.set_xlabel("fine-tune environment steps (target-buffer seeding not counted)")
        ax.set_ylabel("success rate (%)")
        ax.set_ylim(-2, 102)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="best")
        ax.set_title(f"{task}: {p.name} preset, deterministic DDIM evaluation")
        fig.tight_layout()
        path = out_dir / f"learning_curve_{task}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        paths.append(path)
    return paths


def write_report(plan: Plan, results_dir: Path, status: dict[str, str], elapsed_s: float) -> Path:
    """Write report.md, results.json, metrics/*.csv and learning_curve_*.png into `results_dir`."""
    p = plan.preset
    results_dir.mkdir(parents=True, exist_ok=True)
    main = main_numbers(plan)
    verdicts = ordering_verdicts(main, p.eval_episodes)
    tasks = list(p.finetune_tasks)
    seeds_txt = ", ".join(map(str, p.seeds))
    lines = [
        f"# SODP reproduction: `{p.name}` preset",
        "",
        f"Generated {datetime.datetime.now(datetime.UTC).isoformat(timespec='minutes')} by "
        f"`python eval/reproduce.py --preset={p.name} --tables={','.join(plan.tables)}`.",
        "",
        f"- Machine: {machine()}",
        f"- Wall time of the last invocation: {elapsed_s / 60:.1f} min; sum of all step wall times (cached "
        f"steps included): {sum(_wall(plan, n) or 0 for n in plan.steps) / 60:.1f} min",
        f"- Data: SAC (stable-baselines3) for {p.sac_steps:,} env steps per task on "
        f"{', '.join(p.pretrain_tasks)}; pre-training on the first 50% of each buffer (sub-optimal, "
        "no reward, no task id).",
        f"- Pre-training: `lerobot-train --config_path={p.config_path}`, {p.pretrain_steps:,} steps "
        f"multi-task, {p.single_task_steps:,} steps single-task, batch {p.batch_size}.",
        f"- Fine-tuning: `lerobot-sodp-finetune`, {p.ft_iterations} iterations x {p.n_envs} envs x 500 = "
        f"{p.ft_env_steps:,} env steps per run, seeds {seeds_txt}; SAC from scratch gets the same "
        f"{p.ft_env_steps:,} env steps, seeds {', '.join(map(str, p.baseline_seeds))}"
        + (
            f" (its seed-{p.collect_seed} run is the data run itself: same seed and budget)."
            if p.ft_env_steps == p.sac_steps and p.collect_seed in p.baseline_seeds
            else "."
        ),
        f"- Success: `lerobot-eval` (deterministic DDIM), {p.eval_episodes} episodes per checkpoint and "
        f"task, seeds from {p.eval_seed}; SAC: its mean action, same episode count and seeds. Cells: mean ± "
        "sample std over seeds, in %.",
        "",
    ]
    failed = [n for n, s in status.items() if s in ("failed", "skipped")]
    if failed:
        lines += [
            f"**Incomplete**: {len(failed)} step(s) failed or were skipped: {', '.join(failed[:20])}.",
            "",
        ]

    # data
    rows = []
    for t in p.pretrain_tasks:
        buf = plan.sac_buffer(t)
        whole, first, last = (buffer_stats(buf, s) for s in ("all", MAIN_SELECT, NEAR_OPTIMAL))
        if whole is None:
            rows.append([t, "-", "-", "-"])
            continue
        rows.append(
            [t]
            + [
                f"{d['episodes']} ep, {d['transitions']:,} tr, {d['success_share']:.0f}% succ"
                for d in (whole, first, last)
            ]
        )
    lines += [
        "## Data",
        "",
        "Episodes, transitions and share of episodes reaching success in each SAC replay buffer:",
        "",
        md_table(["task", "whole buffer", "first 50% (pre-training)", "last 50% (near-optimal)"], rows),
        "",
    ]

    # main table
    header = ["method"] + tasks + ["mean"]
    rows = []
    singles = ["single_bc"] if p.single_task_finetune else []
    for key in ["pretrained_multi", "pretrained_single", *p.variants, *singles, "sac"]:
        nums = main.get(key, {})
        no_op = no_op_tasks(plan, key) if key in ("bc", "bc_only") else {}
        cells = []
        for t in tasks:
            cell = fmt_cell(nums.get(t))
            if no_op.get(t):
                seeds = f"{no_op[t]} of {len(p.seeds)} seeds"
                cell = (
                    f"no-op ({seeds}: no success to imitate)"
                    if key == "bc_only" and cell == "-"
                    else f"{cell} (BC no-op in {seeds})"
                )
            cells.append(cell)
        rows.append([NAMES[key], *cells, _mean_over_tasks(nums, tasks)])
    lines += ["## Main table: success (%) on the fine-tune tasks", "", md_table(header, rows), ""]
    if any(no_op_tasks(plan, v) for v in ("bc", "bc_only") if v in p.variants):
        lines += [
            "A no-op regulariser made 0 updates: the target buffer stayed empty (no pre-trained rollout, "
            "seeding episode or fine-tune episode succeeded), so BC-only trained nothing and its cell is no "
            "number; the verdicts leave those tasks out.",
            "",
        ]

    # cost table
    rows = []
    for label in ("multi", *(f"single-{t}" for t in tasks)):
        planner = plan.planners.get(label)
        if planner:
            wall = _wall(plan, planner.step)
            rows.append(
                [f"pre-training `{label}`", f"{planner.steps:,} gradient steps", "-",
                 f"{wall / 60:.1f}" if wall else "-"]
            )  # fmt: skip
    for variant in p.variants:
        rows.append([NAMES[variant], *_ft_cost(plan, ("multi",), variant=variant)])
    if p.single_task_finetune:
        rows.append([NAMES["single_bc"], *_ft_cost(plan, tuple(f"single-{t}" for t in tasks), variant="bc")])
    sac_walls = [
        _wall(plan, s.name) for s in plan.find(kind="sac", steps=p.ft_env_steps) if s.meta["task"] in tasks
    ]
    sac_walls = [w for w in sac_walls if w]
    rows.append(
        [NAMES["sac"], f"{p.ft_env_steps:,}", "-", f"{np.mean(sac_walls) / 60:.1f}" if sac_walls else "-"]
    )
    lines += [
        "## Cost per run",
        "",
        md_table(
            ["run", "env steps (fine-tune)", "env steps (target-buffer seeding)", "wall min per run"], rows
        ),
        "",
        f"Up to {p.parallel} fine-tune, SAC or evaluation runs ran side by side (one core each); "
        "lerobot-train "
        f"took {p.train_slots} cores. Wall times are per run, so they include that sharing.",
        "",
    ]

    # orderings
    lines += ["## Does the paper's ordering hold here?", ""]
    lines += [f"- {v.text}" for v in verdicts]
    measured = [v for v in verdicts if v.holds is not None]
    agree = [v.claim for v in measured if v.holds]
    disagree = [v.claim for v in measured if not v.holds]
    noisy = [v.claim for v in measured if v.within_noise]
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

    # optional tables
    extra = {}
    if "forgetting" in plan.tables:
        lines += _forgetting(plan, main, extra)
    if "quality" in plan.tables:
        lines += _quality(plan, extra)
    if "lambda" in plan.tables:
        lines += _lambda(plan, extra)
    if "transfer" in plan.tables:
        lines += _transfer(plan, extra)
    if "adroit" in plan.tables:
        lines += _adroit(plan, extra)

    # curves and CSVs
    pngs = plot_curves(plan, results_dir, main)
    metrics_dir = results_dir / "metrics"
    copied = []
    for s in plan.find(kind="finetune"):
        src = plan.out(s.name) / "metrics.csv"
        if read_done(plan.work, s.name) and src.exists():
            metrics_dir.mkdir(exist_ok=True)
            shutil.copyfile(src, metrics_dir / f"{s.name}.csv")
            copied.append(s.name)
    lines += ["## Learning curves", ""]
    lines += [f"![{png.stem}]({png.name})" for png in pngs] or ["(no finished fine-tune runs)"]
    lines += [
        "",
        "Each point is the fine-tuner's deterministic evaluation "
        f"({p.ft_eval_episodes} episodes every {p.ft_eval_freq} iterations), mean over seeds "
        "(band: min-max); the point at 0 is the pre-trained planner's lerobot-eval success, the star SAC's "
        "final success.",
        "",
        f"Per-run metrics (one row per iteration): `metrics/` ({len(copied)} CSV files, named by step).",
        "",
        "## Steps",
        "",
        md_table(
            ["stage", "steps", "finished", "sum of wall min"],
            [
                [
                    kind,
                    str(len(ss)),
                    str(sum(1 for s in ss if read_done(plan.work, s.name))),
                    f"{sum(_wall(plan, s.name) or 0 for s in ss) / 60:.1f}",
                ]
                for kind in ("sac", "data", "pretrain", "finetune", "eval")
                for ss in [plan.find(kind=kind)]
            ],
        ),  # fmt: skip
        "",
        f"Work files (datasets, checkpoints, logs): `{_shown(plan.work)}` (git-ignored); each step's command "
        "is in `steps/<name>/cmd.txt`, its log in `log.txt`.",
        "",
    ]
    report = results_dir / "report.md"
    report.write_text("\n".join(lines))
    summary = {
        "preset": p.name,
        "tables": list(plan.tables),
        "machine": machine(),
        "elapsed_s": round(elapsed_s, 1),
        "main": main,
        "verdicts": [
            {
                "claim": v.claim,
                "holds": v.holds,
                "diff": v.diff,
                "within_noise": v.within_noise,
                "failing_tasks": list(v.failing_tasks),
            }
            for v in verdicts
        ],  # fmt: skip
        "extra": extra,
        "status": status,
        "wall_s": {n: _wall(plan, n) for n in plan.steps},
    }
    (results_dir / "results.json").write_text(json.dumps(summary, indent=2) + "\n")
    return report


def _forgetting(plan: Plan, main: dict[str, Numbers], extra: dict) -> list[str]:
    p = plan.preset
    multi = plan.planners["multi"]
    header = ["fine-tuned on", "other tasks, pre-trained", *(f"other tasks after `{v}`" for v in p.variants)]
    rows, data = [], {}
    for task in p.finetune_tasks:
        others = [t for t in p.pretrain_tasks if t != task]
        before = [plan.success(multi.step, t) for t in others]
        before = [b for b in before if b is not None]
        row = [task, f"{np.mean(before):.1f}" if len(before) == len(others) and before else "-"]
        data[task] = {"pretrained": before}
        for variant in p.variants:
            per_seed = []
            for s in plan.find(kind="finetune", planner="multi", variant=variant, task=task):
                vals = [plan.success(s.name, t) for t in others]
                if vals and all(v is not None for v in vals):
                    per_seed.append(float(np.mean(vals)))
            data[task][variant] = per_seed
            row.append(fmt_cell(per_seed))
        rows.append(row)
    extra["forgetting"] = data
    return [
        "## Forgetting: success (%) on the other pre-training tasks",
        "",
        "Mean success over the pre-training tasks a model was *not* fine-tuned on, before (the multi-task "
        "planner) and after fine-tuning on the row's task (mean ± std over seeds).",
        "",
        md_table(header, rows),
        "",
    ]


def _quality(plan: Plan, extra: dict) -> list[str]:
    p = plan.preset
    tasks = list(p.finetune_tasks)
    rows, data = [], {}
    for sel in (*p.quality_selections, MAIN_SELECT, NEAR_OPTIMAL):
        label = "multi" if sel == MAIN_SELECT else f"multi-{sel.replace(':', '')}"
        planner = plan.planners.get(label)
        if planner is None:
            continue
        stats = [buffer_stats(plan.sac_buffer(t), sel) for t in p.pretrain_tasks]
        share = (
            f"{sum(s['transitions'] for s in stats):,} tr, "
            f"{np.mean([s['success_share'] for s in stats]):.0f}% succ"
            if all(stats)
            else "-"
        )
        pre = {t: plan.success(planner.step, t) for t in tasks}
        runs = finetune_numbers(plan, planner=label, variant="bc")  # "multi" also has the transfer runs
        ft = {t: v for t, v in runs.items() if t in tasks}
        data[sel] = {"pretrained": pre, "finetuned_bc": ft}
        rows.append(
            [f"`{sel}`" + (" (near-optimal)" if sel == NEAR_OPTIMAL else ""), share]
            + [f"{pre[t]:.1f}" if pre[t] is not None else "-" for t in tasks]
            + [fmt_cell(ft.get(t)) for t in tasks]
        )
    extra["quality"] = data
    header = (
        ["data", "size, episode success"] + [f"{t} pre-trained" for t in tasks] + [f"{t} SODP" for t in tasks]
    )
    return ["## Data quality: which part of the SAC buffers the planner is pre-trained on", "",
            md_table(header, rows), ""]  # fmt: skip


def _lambda(plan: Plan, extra: dict) -> list[str]:
    p = plan.preset
    task = p.lambda_on
    rows, data = [], {}
    for lam in p.lambdas:
        variant = "bc" if lam == 1.0 else f"bc_lam{_lam(lam)}"
        vals = finetune_numbers(plan, planner="multi", variant=variant, task=task).get(task)
        data[_lam(lam)] = vals or []
        rows.append([_lam(lam), fmt_cell(vals)])
    extra["lambda"] = {"task": task, "success": data}
    return [f"## Lambda (BC weight) sensitivity on {task}", "", md_table(["lambda", "success (%)"], rows), ""]


def _transfer(plan: Plan, extra: dict) -> list[str]:
    p = plan.preset
    tasks = list(p.transfer_tasks)
    rows, data = [], {}
    source = f"single-{p.finetune_tasks[0]}"
    for label in ("multi", source):
        planner = plan.planners[label]
        zero = {t: plan.success(planner.step, t) for t in tasks}
        runs = finetune_numbers(plan, planner=label, variant="bc")  # also has the main table's tasks
        ft = {t: v for t, v in runs.items() if t in tasks}
        data[label] = {"zero_shot": zero, "finetuned_bc": ft}
        name = "multi-task planner" if label == "multi" else f"single-task planner ({p.finetune_tasks[0]})"
        rows.append(
            [f"{name}, zero-shot"] + [f"{zero[t]:.1f}" if zero[t] is not None else "-" for t in tasks]
        )
        rows.append([f"{name} + SODP fine-tune"] + [fmt_cell(ft.get(t)) for t in tasks])
    extra["transfer"] = data
    verdict = compare(
        "multi-task > single-task pre-training (after fine-tuning on unseen tasks)",
        data["multi"]["finetuned_bc"],
        data[source]["finetuned_bc"],
        p.eval_episodes,
    )
    return [
        "## Transfer to tasks outside the pre-training data",
        "",
        md_table(["planner"] + tasks, rows),
        "",
        f"- {verdict.text}",
        "",
    ]


def _adroit(plan: Plan, extra: dict) -> list[str]:
    p = plan.preset
    tasks = list(p.adroit_tasks)
    pre: Numbers = {}
    ft: Numbers = {}
    for t in tasks:
        planner = plan.planners[f"adroit-{t}"]
        v = plan.success(planner.step, t)
        if v is not None:
            pre[t] = [v]
        runs = finetune_numbers(plan, planner=planner.label, variant="bc", task=t)
        if runs.get(t):
            ft[t] = runs[t]
    extra["adroit"] = {"pretrained": pre, "finetuned_bc": ft}
    rows = [
        [name] + [fmt_cell(nums.get(t)) for t in tasks] + [_mean_over_tasks(nums, tasks)]
        for name, nums in (("pre-trained point-cloud planner", pre), ("SODP fine-tuned (`reg=bc`)", ft))
    ]
    verdict = compare("SODP > the pre-trained planner on Adroit", ft, pre, p.eval_episodes)
    return [
        "## Adroit with point clouds: SODP vs the pre-trained planner",
        "",
        f"Per task: SAC for {p.adroit_sac_steps:,} steps recording point clouds, the first 30% of its "
        f"buffer (`{ADROIT_SELECT}`) as pre-training data, {p.adroit_pretrain_steps:,} lerobot-train steps "
        f"of `{ADROIT_CONFIG}`, then {p.adroit_ft_env_steps:,} fine-tune env steps per seed.",
        "",
        md_table(["method"] + tasks + ["mean"], rows),
        "",
        f"- {verdict.text}",
        "",
    ]
