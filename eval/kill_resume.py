"""Hard kills: SIGKILL our long-running commands at random moments, rerun them the documented way, compare.

    python eval/kill_resume.py [--kills=12] [--seed=0] [--parts=finetune,convert,collect] [--work=DIR]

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

Prints a table per part and a summary line (faults injected / survived, data lost) for eval/README.md.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl", "WANDB_MODE": "disabled"}
CKPT_FILES = ("pretrained_model/config.json", "pretrained_model/model.safetensors", "training_state")
TRAIN_ENVS = 4  # --finetune.n_envs of the killed fine-tune (its first TRAIN_ENVS env workers train)


# ---- process helpers -------------------------------------------------------------------------------------


def descendants(pid: int) -> list[int]:
    """Every live descendant of `pid` (from /proc's children lists)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        try:
            for task in Path(f"/proc/{p}/task").iterdir():
                kids = (task / "children").read_text().split()
                out.extend(int(k) for k in kids)
                todo.extend(int(k) for k in kids)
        except (FileNotFoundError, ProcessLookupError):
            continue
    return sorted(set(out))


def _stat(pid: int) -> list[str]:
    """/proc/<pid>/stat fields from the state on (field 3), or [] for a process that is gone."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (FileNotFoundError, ProcessLookupError):
        return []


def env_workers(pid: int) -> list[int]:
    """The async env workers of fine-tune process `pid`, oldest first: the forkserver's children (the
    forkserver is the child whose command line runs multiprocessing.forkserver)."""
    for child in descendants(pid):
        try:
            cmdline = Path(f"/proc/{child}/cmdline").read_bytes()
        except (FileNotFoundError, ProcessLookupError):
            continue
        if b"multiprocessing.forkserver" in cmdline:
            workers = [w for w in descendants(child) if _stat(w)]
            return sorted(workers, key=lambda w: int(_stat(w)[19]))  # field 22: start time
    return []


def switches(pid: int) -> int:
    """Context switches of `pid` so far: an env worker blocked waiting for its next command makes none, one
    that steps makes several per step (its IPC), however cheap the env's own CPU time."""
    try:
        lines = Path(f"/proc/{pid}/status").read_text().splitlines()
    except (FileNotFoundError, ProcessLookupError):
        return 0
    return sum(int(line.split()[1]) for line in lines if line.split(":")[0].endswith("ctxt_switches"))


def cpu_ticks(pid: int) -> int:
    fields = _stat(pid)
    return int(fields[11]) + int(fields[12]) if len(fields) > 12 else 0  # utime + stime


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    fields = _stat(pid)
    return bool(fields) and fields[0] != "Z"


def run(cmd: list[str], log: Path, timeout: float = 1800) -> None:
    with open(log, "a") as f:
        res = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=ENV, timeout=timeout)
    if res.returncode != 0:
        raise SystemExit(f"{cmd[0]} failed (exit {res.returncode}); see {log}")


# ---- 1. fine-tune ----------------------------------------------------------------------------------------


def build_planner(work: Path) -> Path:
    """Flat buffers -> lerobot-sodp-convert -> 200 lerobot-train steps: a 39-d state, 4-d action planner."""
    ckpt = work / "pretrain" / "checkpoints" / "last" / "pretrained_model"
    if ckpt.exists():
        return ckpt
    rng = np.random.default_rng(0)
    buffers = work / "buffers"
    buffers.mkdir(parents=True, exist_ok=True)
    n = 20 * 50
    dones = np.zeros(n, np.float32)
    dones[49::50] = 1
    obs = rng.normal(size=(n, 39)).astype(np.float32)
    np.savez(
        buffers / "toy.npz",
        observations=obs,
        actions=np.clip(0.5 + 0.1 * rng.normal(size=(n, 4)), -1, 1).astype(np.float32),
        rewards=rng.normal(size=n).astype(np.float32),
        dones=dones,
    )
    data = work / "data"
    log = work / "pretrain.log"
    run(
        [
            str(BIN / "lerobot-sodp-convert"),
            "--format=flat",
            f"--input={buffers}",
            "--repo_id=local/kill",
            f"--root={data}",
            "--progress=false",
            "--overwrite=true",
        ],
        log,
    )
    shutil.rmtree(work / "pretrain", ignore_errors=True)
    run(
        [
            str(BIN / "lerobot-train"),
            "--policy.type=sodp",
            "--dataset.repo_id=local/kill",
            f"--dataset.root={data}",
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
            "--steps=200",
            "--batch_size=32",
            "--save_freq=200",
            "--log_freq=100",
            "--env_eval_freq=0",
            "--num_workers=0",
            "--wandb.enable=false",
            f"--output_dir={work / 'pretrain'}",
        ],
        log,
    )
    return ckpt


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
            env=ENV,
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
        proc = subprocess.Popen(cmd, stdout=log_file, stderr=subprocess.STDOUT, env=ENV)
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
            n = 100 * 500
            dones = np.zeros(n, np.float32)
            dones[499::500] = 1
            np.savez(
                buffers / f"task{t}.npz",
                observations=g.normal(size=(n, 39)).astype(np.float32),
                actions=g.uniform(-1, 1, (n, 4)).astype(np.float32),
                rewards=g.normal(size=n).astype(np.float32),
                dones=dones,
            )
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
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kills", type=int, default=12, help="kills of the fine-tune (convert/collect: half)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--parts", default="finetune,convert,collect")
    ap.add_argument("--work", type=Path, default=None, help="kept; default a temporary folder")
    args = ap.parse_args()
    rng = random.Random(args.seed)
    work = args.work or Path(tempfile.mkdtemp(prefix="kill_resume_"))
    work.mkdir(parents=True, exist_ok=True)
    parts = args.parts.split(",")
    results = {}
    if "finetune" in parts:
        results["finetune"] = finetune_part(work, args.kills, rng, args.seed)
    if "convert" in parts:
        results["convert"] = convert_part(work, max(5, args.kills // 2), rng)
    if "collect" in parts:
        results["collect"] = collect_part(work, max(5, args.kills // 2), rng)
    (work / "kill_resume.json").write_text(json.dumps(results, indent=2))
    print(report(results))
    if args.work is None:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
