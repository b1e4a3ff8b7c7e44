"""Does a cheaper SAC update ratio learn as well as one update per env step? The check that picks the
collector's default (`--sac.train_freq`).

    python -m eval.sac_learning_check --output_dir=outputs/sac_check --commit   # runs, then the table
    python -m eval.sac_learning_check --report                                  # the table only

UTD 1 and the cheapest ratio run first on every task; a ratio between them runs on a task only once the
cheapest is below UTD 1 there (otherwise the cheapest is the default whatever the others score, and the table
says "not needed"). Every (setting, task, seed) is one `lerobot-sodp-collect --behavior=sac` run with a
deterministic learning curve (`--sac.eval_every`), checkpointed and resumed with `--resume=true`, so a killed
check reruns with the same command and loses at most one checkpoint interval. A finished run's compact results
(its curve and run record, a few kB) are copied to `--results_dir`, inside the repository, and with `--commit`
committed at once, so a fresh clone skips every finished run: the buffers and checkpoints stay in
`--output_dir`. The table reads `--results_dir` and gives each setting's success at each curve step, pooled
over seeds (episodes = seeds x eval episodes), and its verdict against UTD 1 of the same backend: "below" only
when it is lower by more than 2 standard errors of the difference of the two pooled success rates.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

from eval.reproduce_lib.ledger import commit_path
from lerobot_sodp.data.writing.staging import move_into_place, remove_stale_staging, staging_dir

BIN = Path(sys.executable).parent
RESULTS = Path(__file__).resolve().parent / "results" / "sac_learning_check"
TASKS = ("reach-v3", "drawer-close-v3", "window-open-v3")
TRAIN_FREQS = (1, 2, 4)  # gradient_steps 1: UTD 1, 1/2, 1/4
ENDS = (TRAIN_FREQS[0], TRAIN_FREQS[-1])  # UTD 1 and the cheapest ratio: always run


def run_dir(out: Path, backend: str, train_freq: int, task: str, seed: int) -> Path:
    return out / f"{backend}_tf{train_freq}" / f"{task}_seed{seed}"


def command(args, train_freq: int, task: str, seed: int) -> list[str]:
    return [
        str(BIN / "lerobot-sodp-collect"),
        "--behavior=sac",
        f"--sac.backend={args.backend}",
        f"--sac.train_freq={train_freq}",
        "--sac.gradient_steps=1",
        f"--sac.steps={args.steps}",
        f"--sac.eval_every={args.eval_every}",
        f"--sac.eval_episodes={args.eval_episodes}",
        f"--sac.checkpoint_every={args.eval_every}",
        "--resume=true",
        f"--env.task={task}",
        f"--seed={seed}",
        f"--output_dir={run_dir(args.output_dir, args.backend, train_freq, task, seed)}",
        "--progress=false",
    ]


def compact_files(task: str) -> tuple[str, str]:
    return f"{task}_curve.json", f"{task}_sac.json"


def keep(args, train_freq: int, task: str, seed: int) -> Path:
    """Copy a finished run's compact results into the results folder (written to a temporary folder and moved
    into place, so a half-copied run never counts as finished)."""
    source = run_dir(args.output_dir, args.backend, train_freq, task, seed)
    target = run_dir(args.results_dir, args.backend, train_freq, task, seed)
    target.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_staging(target)
    tmp = staging_dir(target)
    tmp.mkdir()
    for name in compact_files(task):
        shutil.copy2(source / name, tmp / name)
    move_into_place(tmp, target)
    if args.commit:
        commit_path(target, f"SAC learning check: {args.backend} train_freq {train_freq}, {task} seed {seed}")
    return target


def curve(out: Path, backend: str, train_freq: int, task: str, seed: int) -> dict[int, float] | None:
    path = run_dir(out, backend, train_freq, task, seed) / f"{task}_curve.json"
    if not path.exists():
        return None
    return {p["env_steps"]: p["success_rate"] for p in json.loads(path.read_text())["points"]}


def pooled(rates: list[float], episodes: int) -> tuple[float, float]:
    """Mean success and its binomial standard error over all the seeds' evaluation episodes."""
    n = episodes * len(rates)
    p = sum(rates) / len(rates)
    return p, math.sqrt(max(p * (1 - p), 0.25 / n) / n)  # floor: a 0% or 100% cell still has noise


def scores(args, task: str, step: int) -> dict[int, tuple[float, float]]:
    """train_freq -> pooled (success, standard error) at `step`, for the settings every seed has reached."""
    out = {}
    for f in TRAIN_FREQS:
        rates = [
            c[step]
            for s in args.seeds
            if (c := curve(args.results_dir, args.backend, f, task, s)) and step in c
        ]
        if len(rates) == len(args.seeds):
            out[f] = pooled(rates, args.eval_episodes)
    return out


def is_below(score: tuple[float, float], base: tuple[float, float]) -> bool:
    return score[0] - base[0] < -2 * math.hypot(score[1], base[1])


def task_scores(args, task: str) -> dict[int, dict[int, tuple[float, float]]]:
    """report step -> `scores` on `task`."""
    return {step: scores(args, task, step) for step in args.report_steps}


def settings_to_run(cells: list[dict[int, tuple[float, float]]]) -> tuple[int, ...]:
    """UTD 1 and the cheapest ratio always; the ones between only once the cheapest is below UTD 1 at some
    report step (`cells`: each report step's `scores`), since otherwise the cheapest is the default whatever
    they score."""
    if ends_scored(cells) and any(is_below(c[ENDS[1]], c[ENDS[0]]) for c in cells):
        return TRAIN_FREQS
    return ENDS


def ends_scored(cells: list[dict[int, tuple[float, float]]]) -> bool:
    """Whether UTD 1 and the cheapest ratio have a score in every report step's `scores`."""
    return all(f in c for c in cells for f in ENDS)


def next_run(args) -> tuple[int, str, int] | None:
    """The next (train_freq, task, seed) to run: every task's UTD 1 and cheapest runs first, then the ratios
    between where the cheapest fell below."""
    for pick in (lambda task: ENDS, lambda task: settings_to_run(list(task_scores(args, task).values()))):
        for task in TASKS:
            freqs = pick(task)
            for seed in args.seeds:
                for f in freqs:
                    if curve(args.results_dir, args.backend, f, task, seed) is None:
                        return f, task, seed
    return None


def table(args) -> str:
    lines = [
        f"SAC learning check ({args.backend}, {args.eval_episodes} deterministic episodes per point, "
        f"seeds {list(args.seeds)}): success % pooled over seeds; verdict vs train_freq 1",
        "",
        "| task | env steps | " + " | ".join(f"train_freq {f}" for f in TRAIN_FREQS) + " |",
        "|---|---:|" + "---:|" * len(TRAIN_FREQS),
    ]
    for task in TASKS:
        per_step = task_scores(args, task)
        to_run = settings_to_run(list(per_step.values()))
        decided = ends_scored(list(per_step.values()))
        for step, cell_scores in per_step.items():
            base = cell_scores.get(TRAIN_FREQS[0])
            cells = []
            for f in TRAIN_FREQS:
                if f not in cell_scores:
                    cells.append("not needed" if f not in to_run and decided else "pending")
                elif f == TRAIN_FREQS[0] or base is None:
                    cells.append(f"{100 * cell_scores[f][0]:.0f}")
                else:
                    below = is_below(cell_scores[f], base)
                    cells.append(f"{100 * cell_scores[f][0]:.0f} ({'below' if below else 'not below'})")
            lines.append(f"| {task} | {step:,} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--output_dir", type=Path, default=Path("outputs/sac_check"), help="buffers, checkpoints")
    ap.add_argument("--results_dir", type=Path, default=RESULTS, help="the finished runs' compact results")
    ap.add_argument("--commit", action="store_true", help="git-commit each finished run's compact results")
    ap.add_argument("--backend", default="sbx", choices=("sbx", "sb3"))
    ap.add_argument("--steps", type=int, default=200_000)
    ap.add_argument("--eval_every", type=int, default=25_000)
    ap.add_argument("--eval_episodes", type=int, default=20)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--report_steps", type=int, nargs="+", default=[100_000, 200_000])
    ap.add_argument("--report", action="store_true", help="print the table of the finished runs only")
    args = ap.parse_args()
    while not args.report and (run := next_run(args)) is not None:
        print(" ".join(command(args, *run)), flush=True)
        subprocess.run(command(args, *run), check=True)
        keep(args, *run)
    print(table(args))


if __name__ == "__main__":
    main()
