"""Hard kills: SIGKILL our long-running commands at random moments, rerun them the documented way, compare.

    python -m eval.kill_resume [--kills=12] [--seed=0] [--parts=finetune,convert,collect] [--work=DIR]

1. `lerobot-sodp-finetune` (a planner pre-trained here by `lerobot-train` on converted buffers, fine-tuned on
   `sodp_toy_target`, saving every iteration): an uninterrupted reference run, then the same command killed
   with SIGKILL (the main process only, as the OOM killer does) after random delays and rerun with
   `--resume=true` until it finishes. Before each rerun: `checkpoints/last` resolves to a complete
   checkpoint (or there is none yet), the env workers are gone within 5 s. At the end: no metrics row lost
   or repeated (iterations 0..N once each), how many rows equal the reference's (a resume restores the run
   exactly, so all should), the final evaluation success against the reference's.
   Each kill is labelled with what the run was doing, sampled from /proc over the 0.1 s before it:
   `checkpoint` (a checkpoint staging folder exists), `rollout` (training env workers step: their context
   switches rise), `evaluation` (evaluation env workers do: the workers started after the n_envs training
   ones), `update` (only the learner does), `startup` (before the first metrics row). The kills cycle through
   targets: a random moment, the next evaluation, the next checkpoint write, the next update, the next
   rollout; a targeted kill waits (polling) until the run is in that phase, so every phase is hit.
2. `lerobot-sodp-convert` and 3. `lerobot-sodp-collect --behavior=random`: killed at random moments; after
   each kill nothing is at `--root` (or a whole dataset, if the command had finished); the same command
   then succeeds without `--overwrite`, and the output folder holds the dataset and nothing else.

Prints a table per part and a summary line (faults injected / survived, data lost) for
docs/benchmarks.md, "Hard kills".
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import time
from pathlib import Path

import numpy as np

from eval.procs import alive, cpu_ticks, descendants, env_workers, switches
from eval.runs import BIN, build_planner, offline_env, run, work_folder, write_flat_buffer

CKPT_FILES = ("pretrained_model/config.json", "pretrained_model/model.safetensors", "training_state")
TRAIN_ENVS = 4  # --finetune.n_envs of the killed fine-tune (its first TRAIN_ENVS env workers train)


# ---- 1. fine-tune ----------------------------------------------------------------------------------------


def finetune_cmd(planner: Path, out: Path, seed: int, resume: bool = False) -> list[str]:
    return [
        str(BIN / "lerobot-sodp-finetune"),
        f"--policy.path={planner}",
        "--env.type=sodp_toy_target",
        "--env.success_distance=0.15",  # tighter than the default 0.5, so that success is not 1 at once
        "--policy.device=cpu",
        f"--finetune.n_envs={TRAIN_ENVS}",
        "--finetune.total_env_steps=10000",
        "--finetune.eval_freq=3",
        "--finetune.n_eval_episodes=8",
        "--finetune.save_freq=1",
        "--finetune.n_init_episodes=4",
        "--finetune.minibatch_size=64",
        "--finetune.torch_threads=1",
        f"--seed={seed}",
        f"--output_dir={out}",
        *(["--resume=true"] if resume else []),
    ]


def checkpoint_state(out: Path) -> str:
    """'none' (no checkpoint yet), 'complete', or what is wrong with `checkpoints/last`."""
    last = out / "checkpoints" / "last"
    if not last.exists() and not last.is_symlink():
        return "none" if not any((out / "checkpoints").glob("[0-9]*")) else "missing last"
    if not last.exists():
        return "dangling last"
    missing = [f for f in CKPT_FILES if not (last / f).exists()]
    return "complete" if not missing else f"incomplete ({missing})"


def partial_checkpoints(out: Path) -> set[str]:
    """The `.<step>.tmp-<pid>-<id>` staging folders now (a save in progress, or what a killed save left)."""
    folder = out / "checkpoints"
    return {p.name for p in folder.glob(".*.tmp-*-*")} if folder.exists() else set()


def phase_of(pid: int, out: Path, started: float, stale: set[str]) -> str:
    """What the fine-tuner is doing, from the 0.1 s before the kill (see the module docstring); `stale`:
    the partial checkpoints a previous kill left (the next save removes them)."""
    if partial_checkpoints(out) - stale:
        return "checkpoint"
    workers = env_workers(pid)
    metrics = out / "metrics.csv"
    if not workers or not metrics.exists() or metrics.stat().st_mtime < started:
        return "startup"
    train, evaluation = workers[:TRAIN_ENVS], workers[TRAIN_ENVS:]
    learner, active = cpu_ticks(pid), {p: switches(p) for p in workers}
    time.sleep(0.1)
    if partial_checkpoints(out) - stale:
        return "checkpoint"
    stepped = {p for p, n in active.items() if switches(p) > n}
    if stepped & set(evaluation):
        return "evaluation"
    if stepped & set(train):
        return "rollout"
    return "update" if cpu_ticks(pid) - learner >= 2 else "idle"  # >= 20 ms of learner CPU in 0.1 s


# The kills cycle through these targets (None: a random moment).
TARGETS = (None, "evaluation", "checkpoint", "update", "rollout")


def metrics_rows(out: Path) -> list[dict]:
    from lerobot_sodp.finetune.metrics import read_metrics

    return read_metrics(out / "metrics.csv") if (out / "metrics.csv").exists() else []


def same_rows(rows: list[dict], ref_rows: list[dict]) -> int:
    """How many metrics rows equal the reference's (timing left out; numbers within 1e-4 relative): a resume
    restores the run exactly, so a killed-and-resumed run should match the uninterrupted one row for row."""

    def same(a: dict, b: dict) -> bool:
        for k in set(a) | set(b):
            if k == "env_steps_per_s":
                continue
            x, y = a.get(k, ""), b.get(k, "")
            if x == y:
                continue
            try:
                if not np.isclose(float(x), float(y), rtol=1e-4, atol=1e-6):
                    return False
            except ValueError:
                return False
        return True

    return sum(same(a, b) for a, b in zip(rows, ref_rows, strict=False))


def final_success(out: Path) -> float:
    rows = [r for r in metrics_rows(out) if r.get("eval_success_rate", "") != ""]
    return float(rows[-1]["eval_success_rate"])


def finetune_part(work: Path, kills: int, rng: random.Random, seed: int) -> dict:
    planner = build_planner(work)
    ref = work / f"ft_reference_seed{seed}"  # a kept --work folder reuses the reference of the same seed only
    timing = work / f"ft_reference_seed{seed}.json"
    if not (ref / "checkpoints" / "last").exists() or not timing.exists():
        shutil.rmtree(ref, ignore_errors=True)
        start = time.monotonic()
        run(finetune_cmd(planner, ref, seed), work / f"ft_reference_seed{seed}.log")
        timing.write_text(json.dumps({"wall_s": time.monotonic() - start}))
    ref_s = json.loads(timing.read_text())["wall_s"]

    out = work / "ft_killed"
    shutil.rmtree(out, ignore_errors=True)
    log = work / "ft_killed.log"
    events, attempt = [], 0
    log_file = log.open("a")
    while True:
        started = time.time()
        proc = subprocess.Popen(
            finetune_cmd(planner, out, seed, resume=attempt > 0),
            stdout=log_file,
            stderr=subprocess.STDOUT,
            env=offline_env(),
        )
        attempt += 1
        if len(events) == kills:
            if proc.wait() != 0:
                raise SystemExit(f"the last rerun failed with exit {proc.returncode}; see {log}")
            break
        # the kills cycle through TARGETS: a random delay, or wait (polling) until the run is in the
        # target phase and kill there; a checkpoint write is caught by its staging folder appearing
        target = TARGETS[len(events) % len(TARGETS)]
        stale = partial_checkpoints(out)
        delay = rng.uniform(5.0, 5.0 + 0.15 * ref_s)  # start-up is ~5-10 s of it
        deadline = time.monotonic() + (ref_s if target else delay)
        phase = None
        while time.monotonic() < deadline and proc.poll() is None:
            if target == "checkpoint" and partial_checkpoints(out) - stale:
                phase = "checkpoint"
                break
            if (
                target in ("evaluation", "update", "rollout")
                and phase_of(proc.pid, out, started, stale) == target
            ):
                phase = target
                break
            time.sleep(0.002 if target == "checkpoint" else 0.05)
        if proc.poll() is not None:
            if proc.returncode != 0:
                raise SystemExit(f"rerun {attempt} failed with exit {proc.returncode}; see {log}")
            break  # it finished before the kill
        phase = phase or phase_of(proc.pid, out, started, stale)
        kids = descendants(proc.pid)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        gone_by = time.monotonic() + 5
        while any(alive(k) for k in kids) and time.monotonic() < gone_by:
            time.sleep(0.1)
        orphans = [k for k in kids if alive(k)]
        for k in orphans:
            os.kill(k, signal.SIGKILL)
        events.append(
            {
                "kill": len(events) + 1,
                "after_s": round(time.time() - started, 1),
                "target": target or "random",
                "phase": phase,
                "checkpoint": checkpoint_state(out),
                "workers_left_after_5s": len(orphans),
            }
        )
    log_file.close()
    rows, ref_rows = metrics_rows(out), metrics_rows(ref)
    iterations = [int(r["iteration"]) for r in rows]
    return {
        "events": events,
        "reruns": attempt - 1,
        "iterations": iterations == sorted(set(iterations))
        and iterations == [int(r["iteration"]) for r in ref_rows],
        "rows": len(rows),
        "reference_rows": len(ref_rows),
        "rows_equal_to_reference": same_rows(rows, ref_rows),
        "final_success": final_success(out),
        "reference_success": final_success(ref),
        "reference_s": round(ref_s, 1),
    }


# ---- 2./3. convert and collect ---------------------------------------------------------------------------


def dataset_part(name: str, cmd: list[str], root: Path, kills: int, rng: random.Random, log: Path) -> dict:
    """Time one clean run, then kill the same command at random moments and check what is left."""
    shutil.rmtree(root.parent, ignore_errors=True)
    root.parent.mkdir(parents=True)
    start = time.monotonic()
    run(cmd, log)
    clean_s = time.monotonic() - start
    shutil.rmtree(root)
    events = []
    log_file = log.open("a")
    for k in range(kills):
        proc = subprocess.Popen(cmd, stdout=log_file, stderr=subprocess.STDOUT, env=offline_env())
        delay = rng.uniform(0.2, 1.0) * clean_s
        time.sleep(delay)
        finished = proc.poll() is not None
        os.kill(proc.pid, signal.SIGKILL) if not finished else None
        proc.wait()
        left = sorted(p.name for p in root.parent.iterdir())
        whole = root.exists() and (root / "meta" / "info.json").exists()
        events.append(
            {
                "kill": k + 1,
                "after_s": round(delay, 1),
                "finished_first": finished,
                "root": "whole dataset" if whole else ("absent" if not root.exists() else "PARTIAL"),
                "left_in_folder": left,
            }
        )
        if root.exists():
            shutil.rmtree(root)
    log_file.close()
    run(cmd, log)  # the same flags, no --overwrite
    left = sorted(p.name for p in root.parent.iterdir())
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    frames = len(LeRobotDataset(cmd_repo_id(cmd), root=root))
    return {
        "name": name,
        "events": events,
        "clean_s": round(clean_s, 1),
        "rerun_ok": True,
        "left_after_rerun": left,
        "frames": frames,
    }


def cmd_repo_id(cmd: list[str]) -> str:
    return next(a.split("=", 1)[1] for a in cmd if a.startswith("--repo_id="))


def convert_part(work: Path, kills: int, rng: random.Random) -> dict:
    buffers = work / "convert_buffers"
    if not buffers.exists():
        buffers.mkdir(parents=True)
        g = np.random.default_rng(1)
        for t in range(4):
            write_flat_buffer(buffers / f"task{t}.npz", g, 100 * 500, 500, success_share=None)
    root = work / "convert_out" / "ds"
    cmd = [
        str(BIN / "lerobot-sodp-convert"),
        "--format=flat",
        f"--input={buffers}",
        "--repo_id=local/kc",
        f"--root={root}",
        "--progress=false",
    ]
    return dataset_part("lerobot-sodp-convert", cmd, root, kills, rng, work / "convert.log")


def collect_part(work: Path, kills: int, rng: random.Random) -> dict:
    root = work / "collect_out" / "ds"
    cmd = [
        str(BIN / "lerobot-sodp-collect"),
        "--env.type=metaworld_state",
        "--env.task=reach-v3",
        "--behavior=random",
        "--n_episodes=16",
        "--repo_id=local/kcol",
        f"--root={root}",
    ]
    return dataset_part("lerobot-sodp-collect", cmd, root, kills, rng, work / "collect.log")


# ---- report ----------------------------------------------------------------------------------------------


def report(results: dict) -> str:
    lines = []
    ft = results.get("finetune")
    faults = survived = lost = 0
    if ft:
        lines += [
            "lerobot-sodp-finetune (sodp_toy_target, save every iteration):",
            "| kill | after s | target | doing | checkpoints/last | workers left after 5 s |",
            "|---|---|---|---|---|---|",
        ]
        for e in ft["events"]:
            lines.append(
                f"| {e['kill']} | {e['after_s']} | {e.get('target', 'random')} | {e['phase']} | "
                f"{e['checkpoint']} | {e['workers_left_after_5s']} |"
            )
        phases = sorted({e["phase"] for e in ft["events"]})
        lines.append(f"phases killed in: {', '.join(phases)}")
        good = [e for e in ft["events"] if e["checkpoint"] in ("complete", "none")]
        faults += len(ft["events"])
        survived += len(good) if ft["iterations"] else 0
        lost += abs(ft["reference_rows"] - ft["rows"])
        lines += [
            f"reruns with --resume=true: {ft['reruns']}, all succeeded; metrics rows {ft['rows']} "
            f"(reference {ft['reference_rows']}), iterations each once and as the reference: "
            f"{ft['iterations']}; rows equal to the reference's (values, timing aside): "
            f"{ft.get('rows_equal_to_reference', '-')} of {ft['reference_rows']}; final eval success "
            f"{ft['final_success']:.2f} vs reference "
            f"{ft['reference_success']:.2f} (reference run {ft['reference_s']} s)",
            "",
        ]
    for key in ("convert", "collect"):
        part = results.get(key)
        if not part:
            continue
        lines += [
            f"{part['name']} (clean run {part['clean_s']} s):",
            "| kill | after s | finished first | --root | folder |",
            "|---|---|---|---|---|",
        ]
        for e in part["events"]:
            lines.append(
                f"| {e['kill']} | {e['after_s']} | {e['finished_first']} | {e['root']} | "
                f"{', '.join(e['left_in_folder']) or '(empty)'} |"
            )
        ok = [e for e in part["events"] if e["root"] != "PARTIAL"]
        faults += len(part["events"])
        survived += len(ok)
        lines += [
            f"rerun without --overwrite: ok, {part['frames']} frames; folder after it: "
            f"{part['left_after_rerun']}",
            "",
        ]
    lines.append(f"faults injected {faults}, survived {survived}, metrics rows lost or repeated {lost}")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(
        prog="python -m eval.kill_resume",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--kills", type=int, default=12, help="kills of the fine-tune (convert/collect: half)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--parts", default="finetune,convert,collect")
    ap.add_argument("--work", type=Path, default=None, help="kept; default a temporary folder")
    args = ap.parse_args()
    rng = random.Random(args.seed)
    parts = args.parts.split(",")
    results = {}
    with work_folder(args.work, "kill_resume_") as work:
        if "finetune" in parts:
            results["finetune"] = finetune_part(work, args.kills, rng, args.seed)
        if "convert" in parts:
            results["convert"] = convert_part(work, max(5, args.kills // 2), rng)
        if "collect" in parts:
            results["collect"] = collect_part(work, max(5, args.kills // 2), rng)
        (work / "kill_resume.json").write_text(json.dumps(results, indent=2))
        print(report(results))


if __name__ == "__main__":
    main()
