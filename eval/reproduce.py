"""Reproduce SODP's claims at CPU scale with our own CLIs.

    python -m eval.reproduce --preset=cpu-small [--tables=main,quality,lambda,transfer,forgetting] [--dry_run]

One command, six stages, each a subprocess of a real CLI:
1. `lerobot-sodp-collect --behavior=sac` per task (SAC's whole replay buffer is kept);
2. `lerobot-sodp-convert --format=flat`: the first 50% (sub-optimal) multi-task and single-task sets, the
   last 50% (near-optimal), and the first 10/20% for the data-quality table;
3. `lerobot-sodp-train` (lerobot-train with the in-memory data path) of the multi-task planner and of a
   single-task planner per fine-tune task;
4. `lerobot-sodp-finetune` per task x variant (reg=bc (SODP), none, kl, pretrain, objective=bc_only) x seed,
   and SAC from scratch with the same env-step budget;
5. `lerobot-eval` of every checkpoint (the SAC models through `eval/reproduce_lib/sac_eval.py`);
6. `eval/results/<preset>/report.md` with the tables, the learning curves and whether the paper's orderings
   hold, plus `results.json` (everything the report shows) and each run's `metrics.csv` under `metrics/`.

Steps run as their inputs are ready, at most the preset's `parallel` cores at once (one per fine-tune, SAC or
evaluation run; lerobot-sodp-train takes `train_slots`), as local subprocesses or, with `--executor=ray`, as
tasks on a Ray cluster. Each step's folder `work/steps/<name>/` gets `done.json` last; a rerun skips finished
steps and redoes unfinished ones, so an interrupted run continues where it stopped. Work files (buffers,
datasets, checkpoints, logs) go to `eval/results/<preset>/work/`, git-ignored. Every finished step is also
recorded in the ledger `eval/results/<preset>/steps/<name>/` (its compact outputs, and the multi-task planner
and its data): with `--commit` each entry is committed as it lands, so a fresh clone continues the run from
the repository alone (`eval/reproduce_lib/ledger.py`). Presets and their budgets:
`eval/reproduce_lib/presets.py`; the tables, each with its steps, results and report section:
`eval/reproduce_lib/tables/`.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import sys
import time
from pathlib import Path

from eval.reproduce_lib.executors import make_executor
from eval.reproduce_lib.ledger import Ledger
from eval.reproduce_lib.plan import Plan
from eval.reproduce_lib.presets import CORE_VARIANTS, PRESETS
from eval.reproduce_lib.report import rewrite_report, write_report
from eval.reproduce_lib.results import RESULTS, read_results
from eval.reproduce_lib.steps import Step, read_done, restore_finished, run_steps
from eval.reproduce_lib.tables import TABLES, build_plan
from eval.runs import REPO_ROOT


def hold_work_lock(work: Path):
    """An exclusive lock on `work`: a second invocation on the same folder would delete the folders of steps
    the first one is still running (unfinished steps are redone from scratch)."""
    work.mkdir(parents=True, exist_ok=True)
    fh = open(work / ".lock", "w")  # noqa: SIM115 (kept open: the lock lives as long as the process)
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        fh.close()
        raise SystemExit(
            f"eval.reproduce: another reproduction is running on {work} (it holds {work / '.lock'}); "
            "wait for it or stop it (Ctrl-C / kill: it stops its steps) before starting again."
        ) from None
    return fh


def core_steps(plan: Plan) -> list[Step]:
    """The core comparison's fine-tunes and evaluations, the multi-task planner's evaluations, and every step
    they depend on, in plan order."""
    multi = plan.planners["multi"].step
    core = {s.name for s in plan.find(kind="finetune", planner="multi") if s.meta["variant"] in CORE_VARIANTS}
    wanted = core | {s.name for s in plan.find(kind="eval") if s.meta["model"] in core | {multi}}
    todo = list(wanted)
    while todo:
        for dep in plan.steps[todo.pop()].deps:
            if dep not in wanted:
                wanted.add(dep)
                todo.append(dep)
    return [s for s in plan.steps.values() if s.name in wanted]


def parse_tables(spec: str) -> tuple[str, ...]:
    """'main' is always included; the order of TABLES is kept."""
    wanted = {t.strip() for t in spec.split(",") if t.strip()} | {"main"}
    unknown = sorted(wanted - set(TABLES))
    if unknown:
        raise SystemExit(f"eval.reproduce: --tables: unknown {unknown}; choose from {','.join(TABLES)}")
    return tuple(t for t in TABLES if t in wanted)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m eval.reproduce",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--preset", required=True, choices=sorted(PRESETS))
    ap.add_argument("--tables", default="main", help=f"comma list of {','.join(TABLES)} (main always)")
    ap.add_argument(
        "--dry_run", action="store_true", help="print every step's command and cache state; run nothing"
    )
    ap.add_argument("--results_dir", type=Path, help="default: eval/results/<preset>")
    ap.add_argument("--parallel", type=int, help="cores to use at once (default: the preset's)")
    ap.add_argument(
        "--core_only",
        action="store_true",
        help="run only the core comparison (SODP, PPO alone, BC-only from the multi-task planner), the "
        "pre-trained planner's evaluations and what they need; the report shows the other rows as '-'",
    )
    ap.add_argument(
        "--commit",
        action="store_true",
        help="git-commit each step's ledger entry (eval/results/<preset>/steps/<name>/) as soon as it lands",
    )
    ap.add_argument(
        "--executor",
        default="local",
        choices=("local", "ray"),
        help="local subprocesses, or Ray tasks with each step's cores and GPUs (pip install -e '.[ray]')",
    )
    ap.add_argument(
        "--ray_address",
        help="ray.init(address=...): 'auto' or host:port of a running cluster (default: a local Ray instance "
        "of --parallel cores)",
    )
    ap.add_argument(
        "--report_only",
        action="store_true",
        help="rewrite the report from the finished steps (from results.json when the work folder has none)",
    )
    args = ap.parse_args(argv)
    preset = PRESETS[args.preset]
    tables = parse_tables(args.tables)
    results = args.results_dir or REPO_ROOT / "eval" / "results" / preset.name
    work = results / "work"
    plan = build_plan(preset, tables, work)
    steps = core_steps(plan) if args.core_only else list(plan.steps.values())
    ledger = Ledger(results / "steps", commit=args.commit)
    slots = args.parallel or preset.parallel
    print(f"preset {preset.name}: {len(steps)} steps, tables {','.join(tables)}, {slots} cores, work {work}")
    if args.dry_run:
        status = run_steps(steps, work, slots, dry_run=True, ledger=ledger)
        todo = sum(1 for s in status.values() if s == "dry_run")
        print(f"{todo} of {len(steps)} steps would run ({len(steps) - todo} cached)")
        return 0
    start = time.time()
    last_run = work / "last_run.json"  # the wall time of the last full invocation, for --report_only
    saved = results / RESULTS
    if args.report_only:
        restore_finished(steps, work, ledger)
    if args.report_only and saved.exists() and not any(read_done(work, s.name) for s in steps):
        # the work folder is git-ignored (a fresh clone has none): results.json holds the whole report
        try:
            kept = read_results(results)
        except ValueError as e:
            raise SystemExit(f"eval.reproduce: {e}") from None
        if kept["preset"] != preset.name:
            raise SystemExit(f"eval.reproduce: {saved} is of preset {kept['preset']}, not {preset.name}")
        print(f"no finished steps in {work}: re-rendering from {saved}")
        return _finish(rewrite_report(results), kept["status"], start)
    if args.report_only:
        status = {s.name: ("cached" if read_done(work, s.name) else "missing") for s in steps}
        elapsed = json.loads(last_run.read_text())["elapsed_s"] if last_run.exists() else 0.0
    else:
        os.environ.setdefault("MUJOCO_GL", "egl")
        lock = hold_work_lock(work)  # noqa: F841 (held until the process exits)
        executor = make_executor(args.executor, args.ray_address, slots)
        if args.executor == "ray" and not args.parallel:
            slots = executor.cluster_cpus()
        try:
            status = run_steps(steps, work, slots, cwd=REPO_ROOT, ledger=ledger, executor=executor)
        finally:
            executor.close()
        elapsed = time.time() - start
        last_run.write_text(json.dumps({"elapsed_s": round(elapsed, 1), "tables": list(tables)}) + "\n")
    return _finish(write_report(plan, results, status, elapsed), status, start)


def _finish(report: Path, status: dict[str, str], start: float) -> int:
    """Print the report and which steps did not finish; the exit code says whether all did."""
    bad = sorted(n for n, s in status.items() if s in ("failed", "skipped", "missing"))
    print(f"\nreport: {report} ({(time.time() - start) / 60:.1f} min)")
    if bad:
        print(f"{len(bad)} step(s) did not finish: {', '.join(bad)}")
    print(report.read_text())
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
