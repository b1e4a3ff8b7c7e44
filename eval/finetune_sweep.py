"""Fine-tune settings or regularisers side by side, over tasks and seeds, scored by lerobot-eval.

    .venv/bin/python -m eval.finetune_sweep --policy_path=CKPT --tasks=reach-v3,drawer-close-v3 \
        --seeds=0,1,2 --arm 'bc=--finetune.reg=bc' --arm 'none=--finetune.reg=none' \
        --arm 'bc_only=--finetune.reg=bc --finetune.objective=bc_only' \
        --results_dir=eval/results/rl_finetune [--total_env_steps=150000] [-- flags for every run]
    .venv/bin/python -m eval.finetune_sweep --env=pusht --tasks=PushT-v0 --policy_path=CKPT ...

`--env` picks the env of every fine-tune and lerobot-eval (`metaworld_state`, or LeRobot's `pusht` in its
state mode); `--env_flags` adds env flags to both (`--env_flags=--env.split_state=true`: the observations a
LeRobot DiffusionPolicy takes on Meta-World).

Each arm is a name and the lerobot-sodp-finetune flags that make it (on top of the flags after `--`); every
(arm, task, seed) is one fine-tune run and one lerobot-eval of its final checkpoint (deterministic DDIM,
`--eval_episodes` episodes from a fixed seed), and the pre-trained planner is evaluated on each task the same
way, sampling with the fine-tuned chain's DDIM steps (`--finetune.ddim_steps` after `--`, else the
fine-tuner's default) and the `--policy.*` flags after `--`, as every fine-tuned checkpoint does. Runs are
cached steps (eval/reproduce_lib/steps.py) under `<results_dir>/work/`, so an interrupted or extended sweep
continues where it stopped; at most `--parallel` run at once (each fine-tune uses one learner thread plus its
env workers). Each finished step's compact results (a fine-tune's metrics.csv, an
evaluation's eval_info.json) are recorded in the ledger `<results_dir>/steps/` (eval/reproduce_lib/ledger.py)
and, with `--commit`, git-committed at once: a fresh clone of the repository then skips every finished run
and reports it, and reruns only what had not finished (the checkpoints stay in the work folder). Writes
`<results_dir>/results.json`, `report.md` (mean ± std over seeds, change from the pre-trained planner, and
each pair of arms compared on the mean over tasks with 2-standard-error bounds) and `curve_<task>.png`
(in-training evaluation success against env steps, mean over seeds).
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

from eval.reproduce_lib.figures import aligned, mean_with_band, success_figure
from eval.reproduce_lib.ledger import Ledger
from eval.reproduce_lib.markdown import fmt_cell, md_table, mean_over_tasks
from eval.reproduce_lib.steps import Step, read_done, run_steps, step_dir, sync_finished
from eval.reproduce_lib.verdicts import compare
from eval.runs import BIN, offline_env
from lerobot_sodp.finetune.config import FinetuneConfig
from lerobot_sodp.finetune.metrics import read_metrics


def parse_arm(spec: str) -> tuple[str, list[str]]:
    name, sep, flags = spec.partition("=")
    if not sep or not name.strip() or not name.replace("_", "").replace("-", "").isalnum():
        raise SystemExit(f"--arm must be NAME=FLAGS with a plain name, got {spec!r}")
    return name.strip(), shlex.split(flags)


def run_env() -> dict[str, str]:
    """Every run offline, one OpenMP/MKL thread (two runs share the 2 cores)."""
    return offline_env(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")


# Per env: the flags of every run, and those of its evaluations only (no video frames rendered on a CPU).
ENVS = {
    "metaworld_state": (
        ["--env.type=metaworld_state"],
        ["--env.render_size=64", "--env.render_frames=false"],
    ),
    "pusht": (["--env.type=pusht", "--env.obs_type=environment_state_agent_pos"], []),
}


def env_flags(args, task: str, evaluation: bool = False) -> list[str]:
    """`--env.*` flags of a run on `task` (an evaluation's too with `evaluation`)."""
    every, eval_only = ENVS[args.env]
    return [*every, f"--env.task={task}", *shlex.split(args.env_flags), *(eval_only if evaluation else [])]


EVAL_INFO = "out/eval_info.json"
METRICS = "out/metrics.csv"
CHECKPOINT = "out/checkpoints/last/pretrained_model/model.safetensors"


def chain_steps(common: list[str]) -> int | None:
    """DDIM steps of the fine-tuned chain, which every fine-tuned checkpoint then samples with: the last
    `--finetune.ddim_steps` of the flags given to every run, else the fine-tuner's default (None: the
    checkpoint's own)."""
    given = [f.split("=", 1)[1] for f in common if f.startswith("--finetune.ddim_steps=")]
    if not given:
        return FinetuneConfig().ddim_steps
    return None if given[-1].lower() in ("none", "null") else int(given[-1])


def pretrained_policy_flags(common: list[str]) -> list[str]:
    """The `--policy.*` flags the pre-trained planner is scored with: those given to every run
    (`--policy.n_action_steps=8`, say), which each fine-tuned checkpoint is saved with, and the fine-tuned
    chain's DDIM steps in place of the checkpoint's own (`chain_steps`; None keeps the flags' own)."""
    own = ("--policy.path=", "--policy.device=")
    flags = [f for f in common if f.startswith("--policy.") and not f.startswith(own)]
    steps = chain_steps(common)
    if steps is None:
        return flags
    steps_flag = "--policy.num_inference_steps="
    return [*(f for f in flags if not f.startswith(steps_flag)), f"{steps_flag}{steps}"]


def eval_step(
    name: str, ckpt: Path, task: str, args, deps: tuple[str, ...], work: Path,
    policy_flags: tuple[str, ...] = (),
) -> Step:  # fmt: skip
    """lerobot-eval of `ckpt` on `task`, with further `--policy.*` flags `policy_flags`."""
    cmd = [
        str(BIN / "lerobot-eval"), f"--policy.path={ckpt}", *env_flags(args, task, evaluation=True),
        f"--eval.n_episodes={args.eval_episodes}", f"--eval.batch_size={args.eval_episodes}",
        "--eval.use_async_envs=false", "--policy.device=cpu", f"--seed={args.eval_seed}",
        f"--output_dir={step_dir(work, name) / 'out'}",
        *policy_flags,
    ]  # fmt: skip
    meta = {"kind": "eval", "task": task}
    return Step(name, cmd, deps=deps, env=run_env(), meta=meta, keep=(EVAL_INFO,))


def build_steps(args, arms: dict[str, list[str]], common: list[str], work: Path) -> list[Step]:
    steps = []
    # the starting point of every fine-tune samples with the fine-tuned chain's DDIM steps: a checkpoint's own
    # count may differ, and the pre-trained row would then score another sampler, not the start
    for task in args.tasks:
        name, ckpt = f"eval_pretrained_{task}", Path(args.policy_path)
        steps.append(eval_step(name, ckpt, task, args, (), work, tuple(pretrained_policy_flags(common))))
    for seed in args.seeds:
        for task in args.tasks:
            for arm, flags in arms.items():
                name = f"ft_{arm}_{task}_seed{seed}"
                out = step_dir(work, name) / "out"
                cmd = [
                    str(BIN / "lerobot-sodp-finetune"), f"--policy.path={args.policy_path}",
                    *env_flags(args, task),
                    f"--finetune.total_env_steps={args.total_env_steps}",
                    f"--finetune.n_eval_episodes={args.curve_episodes}",
                    f"--finetune.eval_freq={args.curve_every}", "--finetune.torch_threads=1",
                    "--policy.device=cpu", f"--seed={seed}", f"--output_dir={out}", *common, *flags,
                ]  # fmt: skip
                meta = {"kind": "finetune", "arm": arm, "task": task, "seed": seed}
                ckpt = out / "checkpoints" / "last" / "pretrained_model"
                # its evaluation reads the checkpoint, which the ledger does not keep: a fine-tune finished
                # only in the ledger runs again when its evaluation has still to run
                steps.append(
                    Step(name, cmd, env=run_env(), meta=meta, keep=(METRICS,), provides=(CHECKPOINT,))
                )
                steps.append(eval_step(f"eval_{name}", ckpt, task, args, (name,), work))
    return steps


def eval_metrics(work: Path, eval_name: str, task: str) -> dict | None:
    """lerobot-eval's metrics of `task`: its group (our multi-task envs group by task), or the only group (a
    LeRobot env, such as pusht, groups by env type). None until the step has finished."""
    info = step_dir(work, eval_name) / EVAL_INFO
    if not (read_done(work, eval_name) and info.exists()):
        return None
    groups = json.loads(info.read_text())["per_group"]
    return groups[task] if task in groups or len(groups) != 1 else next(iter(groups.values()))


def success(work: Path, eval_name: str, task: str) -> float | None:
    metrics = eval_metrics(work, eval_name, task)
    return None if metrics is None else float(metrics["pc_success"])


def max_reward(work: Path, eval_name: str, task: str) -> float | None:
    """The mean over episodes of each episode's highest reward (PushT's: the T's goal coverage / 0.95, capped
    at 1), in %."""
    metrics = eval_metrics(work, eval_name, task)
    return None if metrics is None else 100 * float(metrics["avg_max_reward"])


def collect_results(args, arms: dict[str, list[str]], work: Path) -> dict:
    results: dict = {"pretrained": {}, "arms": {a: {} for a in arms}, "curves": {}, "wall_min": {}}
    results["max_reward"] = {"pretrained": {}, **{a: {} for a in arms}}
    for task in args.tasks:
        v = success(work, f"eval_pretrained_{task}", task)
        if v is not None:
            results["pretrained"][task] = [v]
            results["max_reward"]["pretrained"][task] = [max_reward(work, f"eval_pretrained_{task}", task)]
    for arm in arms:
        for task in args.tasks:
            for seed in args.seeds:
                name = f"ft_{arm}_{task}_seed{seed}"
                v = success(work, f"eval_{name}", task)
                if v is None:
                    continue
                results["arms"][arm].setdefault(task, []).append(v)
                results["max_reward"][arm].setdefault(task, []).append(max_reward(work, f"eval_{name}", task))
                rows = read_metrics(step_dir(work, name) / METRICS)
                curve = [
                    (int(r["env_steps"]), 100 * float(r["eval_success_rate"]))
                    for r in rows
                    if r["eval_success_rate"] != ""
                ]
                reg_updates = sum(int(r["reg_updates"] or 0) for r in rows if r["phase"] == "train")
                results["curves"].setdefault(arm, {}).setdefault(task, {})[str(seed)] = curve
                results.setdefault("reg_updates", {}).setdefault(arm, {}).setdefault(task, {})[str(seed)] = (
                    reg_updates
                )
                done = read_done(work, name)
                results["wall_min"].setdefault(arm, []).append(round(done["wall_s"] / 60, 1))
    return results


def plot_curves(results: dict, tasks: list[str], out_dir: Path) -> list[Path]:
    """curve_<task>.png: in-training evaluation success against env steps per arm, mean over seeds."""
    paths = []
    for task in tasks:
        path = out_dir / f"curve_{task}.png"
        title = f"{task}: mean over seeds, band = min..max"
        legend = {"loc": "upper left", "fontsize": 8}
        with success_figure(path, title, "fine-tune env steps", size=(6, 4),
                            ylabel="success % (in-training evaluation)", legend=legend) as ax:  # fmt: skip
            for arm, per_task in results["curves"].items():
                seeds = list(per_task.get(task, {}).values())
                if seeds:
                    mean_with_band(ax, *aligned(seeds), label=f"{arm} ({len(seeds)} seeds)")
        paths.append(path)
    return paths


def max_reward_section(args, arms: dict[str, list[str]], results: dict) -> list[str]:
    """PushT's second measure: the average over episodes of each episode's highest coverage reward, per arm,
    with the same verdicts (its binomial bound is an upper bound for any score in [0, 100])."""
    table = results["max_reward"]
    header = ["arm", *args.tasks, "mean"]
    rows = [[arm, *[fmt_cell(table[arm].get(t)) for t in args.tasks], mean_over_tasks(table[arm], args.tasks)]
            for arm in ["pretrained", *arms]]  # fmt: skip
    verdicts = [compare(f"{a} > pre-trained", table[a], table["pretrained"], args.eval_episodes).text
                for a in arms]  # fmt: skip
    return [
        "## Average max reward (%)",
        "",
        "Each episode's highest reward (PushT: goal coverage / 0.95, capped at 1), averaged over episodes; "
        "mean ± std over seeds.",
        "",
        md_table(header, rows),
        "",
        *[f"- {v}" for v in verdicts],
        "",
    ]


def write_report(args, arms: dict[str, list[str]], common: list[str], results: dict, out_dir: Path) -> Path:
    tasks = args.tasks
    header = ["arm", *tasks, "mean", "change from pre-trained"]
    pre = results["pretrained"]
    rows = [["pre-trained", *[fmt_cell(pre.get(t)) for t in tasks], mean_over_tasks(pre, tasks), ""]]
    for arm in arms:
        nums = results["arms"][arm]
        cells = []
        for t in tasks:
            cell = fmt_cell(nums.get(t))
            no_op = [s for s, n in results.get("reg_updates", {}).get(arm, {}).get(t, {}).items() if n == 0]
            if "bc_only" in arm and no_op:
                cell += f" (no-op: regulariser never applied, seeds {','.join(no_op)})"
            cells.append(cell)
        mean = mean_over_tasks(nums, tasks)
        base = mean_over_tasks(pre, tasks)
        change = f"{float(mean) - float(base):+.1f}" if "-" not in (mean, base) else "-"
        rows.append([arm, *cells, mean, change])
    names = list(arms)
    verdicts = [
        compare(f"{a} > {b}", results["arms"][a], results["arms"][b], args.eval_episodes).text
        for i, a in enumerate(names)
        for b in names[i + 1 :]
    ]
    verdicts += [
        compare(f"{a} > pre-trained", results["arms"][a], pre, args.eval_episodes).text for a in names
    ]
    walls = {a: w for a, w in results["wall_min"].items() if w}
    coverage = max_reward_section(args, arms, results) if args.env == "pusht" else []
    lines = [
        f"# Fine-tune sweep: {', '.join(names)}",
        "",
        f"Planner `{args.policy_path}`; {args.total_env_steps} fine-tune env steps per run; seeds "
        f"{','.join(map(str, args.seeds))}; lerobot-eval of each final checkpoint, {args.eval_episodes} "
        f"episodes from seed {args.eval_seed} (deterministic DDIM). Success in %, mean ± std over seeds.",
        "",
        md_table(header, rows),
        "",
        "## Verdicts (2 standard errors: the larger of the seed spread's and the binomial one)",
        "",
        *[f"- {v}" for v in verdicts],
        "",
        *coverage,
        "## Runs",
        "",
        f"Flags of every run: `{' '.join(common) or '(defaults)'}`",
        "",
        *[f"- `{a}`: `{' '.join(f) or '(no extra flags)'}`" for a, f in arms.items()],
        "",
        f"Wall minutes per fine-tune run (at most {args.parallel} at once in the last invocation): "
        + "; ".join(f"{a} {min(w)}-{max(w)}" for a, w in walls.items()),
        "",
        *[f"![{t}](curve_{t}.png)" for t in tasks],
        "",
    ]
    path = out_dir / "report.md"
    path.write_text("\n".join(lines))
    return path


def parse_args(argv: list[str]) -> tuple[argparse.Namespace, dict[str, list[str]], list[str]]:
    """The sweep's own flags, its arms and the flags after `--` (given to every fine-tune)."""
    common = argv[argv.index("--") + 1 :] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    ap = argparse.ArgumentParser(
        prog="python -m eval.finetune_sweep",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--policy_path", required=True)
    ap.add_argument("--env", choices=sorted(ENVS), default="metaworld_state")
    ap.add_argument("--env_flags", default="", help="env flags of every fine-tune and evaluation")
    ap.add_argument("--tasks", required=True, type=lambda s: [t for t in s.split(",") if t])
    ap.add_argument("--seeds", default="0", type=lambda s: [int(x) for x in s.split(",")])
    ap.add_argument("--arm", action="append", required=True, help="NAME=FLAGS (repeat)")
    ap.add_argument("--results_dir", required=True, type=Path)
    ap.add_argument("--total_env_steps", type=int, default=150_000)
    ap.add_argument("--eval_episodes", type=int, default=20)
    ap.add_argument("--eval_seed", type=int, default=100_000)
    ap.add_argument("--curve_episodes", type=int, default=10, help="in-training evaluation episodes")
    ap.add_argument("--curve_every", type=int, default=4, help="in-training evaluation every N iterations")
    ap.add_argument("--parallel", type=int, default=2)
    ap.add_argument("--report_only", action="store_true")
    ap.add_argument("--commit", action="store_true", help="git-commit each finished step's ledger entry")
    args = ap.parse_args(argv)
    return args, dict(parse_arm(a) for a in args.arm), common


def main(argv: list[str] | None = None) -> int:
    args, arms, common = parse_args(sys.argv[1:] if argv is None else argv)
    out_dir = args.results_dir
    work = out_dir / "work"
    start = time.time()
    ledger = Ledger(out_dir / "steps", commit=args.commit)
    steps = build_steps(args, arms, common, work)
    if args.report_only:
        sync_finished(steps, work, ledger)
    else:
        status = run_steps(steps, work, args.parallel, cwd=Path.cwd(), ledger=ledger)
        bad = sorted(n for n, s in status.items() if s in ("failed", "skipped"))
        if bad:
            print(f"{len(bad)} step(s) did not finish: {', '.join(bad)}")
    results = collect_results(args, arms, work)
    results.update(
        policy_path=str(args.policy_path),
        tasks=args.tasks,
        seeds=args.seeds,
        arm_flags=arms,
        common_flags=common,
        total_env_steps=args.total_env_steps,
        eval_episodes=args.eval_episodes,
    )
    (out_dir / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    plot_curves(results, args.tasks, out_dir)
    report = write_report(args, arms, common, results, out_dir)
    print(report.read_text())
    print(f"({(time.time() - start) / 60:.1f} min)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
