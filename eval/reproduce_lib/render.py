"""Rendering: a results.json dict -> the text of report.md, reading nothing else.

Pure, so a report can be rebuilt from results.json alone (and tested on it); the numbers are formatted here
and in the tables' `render` (`markdown.py`), nowhere else: the dict keeps them raw (seconds, per-seed
percentages), the verdicts' texts as judged. This module writes what frames the tables: the header (the
command, the machine, the budgets) and the closing sections (learning curves, steps).
"""

from __future__ import annotations

from types import SimpleNamespace

from eval.reproduce_lib.markdown import md_table
from eval.reproduce_lib.tables import EXTRA_TABLES, MAIN
from eval.reproduce_lib.tables.main import figure_tasks, sac_budget


def sac_label(sac_args) -> str:
    """The SAC implementation and update ratio a preset's data runs use: its `--sac.*` flags, or the
    collector's earlier one where a preset predates them (docs/decisions/0011-sac-implementation.md)."""
    flags = dict(a.removeprefix("--sac.").split("=", 1) for a in sac_args if a.startswith("--sac."))
    if "backend" not in flags:
        return "stable-baselines3"
    name = {"sb3": "stable-baselines3"}.get(flags["backend"], flags["backend"])
    updates = flags.get("gradient_steps", "1")
    return f"{name}, {updates} update(s) per {flags.get('train_freq', '1')} env steps"


def render_report(results: dict) -> str:
    """report.md's text from a results.json dict (`results.collect_results`)."""
    p = SimpleNamespace(**results["settings"])
    lines = _header(results, p) + MAIN.render(results, p)
    for table in EXTRA_TABLES:
        if table.name in results["extra"]:
            lines += table.render(results["extra"][table.name], p)
    lines += _curves_and_steps(results, p)
    return "\n".join(lines)


def _header(r: dict, p: SimpleNamespace) -> list[str]:
    seeds_txt = ", ".join(map(str, p.seeds))
    sac_steps = sac_budget(p)
    lines = [
        f"# SODP reproduction: `{p.name}` preset",
        "",
        f"Generated {r['generated']} by "
        f"`python -m eval.reproduce --preset={p.name} --tables={','.join(r['tables'])}`.",
        "",
        f"- Machine: {r['machine']}",
        (
            f"- Wall time of the last invocation: {r['elapsed_s'] / 60:.1f} min"
            if r["elapsed_s"]
            else "- Wall time of the last invocation: not recorded (it was interrupted; its steps are cached)"
        )
        + f"; sum of all step wall times (cached steps included): "
        f"{sum(w or 0 for w in r['wall_s'].values()) / 60:.1f} min",
        f"- Data: SAC ({sac_label(getattr(p, 'sac_args', ()))}) for {p.sac_steps:,} env steps per task on "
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
                f"{r['ledger']['mb']:.1f} MB committed (the multi-task planner"
                + (
                    " and its pre-training data included"
                    if getattr(p, "commit_pretrain_data", True)
                    else ' included; its pre-training data is not: eval/README.md, "Reproduction workflow"'
                )
                + "): a fresh clone continues this run from it."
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
