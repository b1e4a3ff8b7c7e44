"""Hard kills: SIGKILL our long-running commands at random moments, rerun them the documented way, compare.

    python eval/kill_resume.py [--kills=12] [--seed=0] [--parts=finetune,convert,collect] [--work=DIR]

1. `lerobot-sodp-finetune` (a planner pre-trained here by `lerobot-train` on converted buffers, fine-tuned on
   `sodp_toy_target`, saving every iteration): an uninterrupted reference run, then the same command killed
   with SIGKILL (the main process only, as the OOM killer does) after random delays and rerun with
   `--resume=true` until it finishes. Before each rerun: `checkpoints/last` resolves to a complete
   checkpoint (or there is none yet), the env workers are gone within 5 s. At the end: no metrics row lost
   or repeated (iterations 0..N once each), the final evaluation success against the reference's.
   Each kill is labelled with what the run was doing (`checkpoint` if a checkpoint staging folder existed,
   else `env steps` if env workers were using the CPU (rollout or evaluation), `learner busy` if only the
   learner was (sampling chunks or updating), `startup` before the first metrics row), sampled from /proc
   over the 0.1 s before the kill; every third kill waits for a checkpoint write and lands inside it.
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


def cpu_ticks(pid: int) -> int:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return int(fields[11]) + int(fields[12])  # utime + stime
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return 0


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        return state != "Z"
    except (ProcessLookupError, FileNotFoundError):
        return False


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
        "--finetune.n_envs=4",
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
    kids = descendants(pid)
    metrics = out / "metrics.csv"
    if not kids or not metrics.exists() or metrics.stat().st_mtime < started:
        return "startup"
    before = {p: cpu_ticks(p) for p in [pid, *kids]}
    time.sleep(0.1)
    if partial_checkpoints(out) - stale:
        return "checkpoint"
    busy = {p: cpu_ticks(p) - t for p, t in before.items()}
    if sum(v for p, v in busy.items() if p != pid) >= 2:  # >= 20 ms of env-worker CPU in 0.1 s
        return "env steps"
    return "learner busy" if busy[pid] >= 2 else "idle"


def metrics_rows(out: Path) -> list[dict]:
    from lerobot_sodp.finetune.metrics import read_metrics

    return read_metrics(out / "metrics.csv") if (out / "metrics.csv").exists() else []


def final_success(out: Path) -> float:
    rows = [r for r in metrics_rows(out) if r.get("eval_success_rate", "") != ""]
    return float(rows[-1]["eval_success_rate"])


def finetune_part(work: Path, kills: int, rng: random.Random, seed: int) -> dict:
    planner = build_planner(work)
    ref = work / "ft_reference"
    if not (ref / "checkpoints" / "last").exists():
        shutil.rmtree(ref, ignore_errors=True)
        start = time.monotonic()
        run(finetune_cmd(planner, ref, seed), work / "ft_reference.log")
        ref_s = time.monotonic() - start
    else:
        ref_s = json.loads((work / "ft_reference.json").read_text())["wall_s"]
    (work / "ft_reference.json").write_text(json.dumps({"wall_s": ref_s}))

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
        # every third kill waits for a checkpoint write (a staging folder) and kills inside it; the others
        # kill after a random delay
        at_checkpoint = len(events) % 3 == 2
        stale = partial_checkpoints(out)
        delay = rng.uniform(5.0, 5.0 + 0.15 * ref_s)  # start-up is ~5-10 s of it
        deadline = time.monotonic() + (ref_s if at_checkpoint else delay)
        phase = None
        while time.monotonic() < deadline and proc.poll() is None:
            if at_checkpoint and partial_checkpoints(out) - stale:
                phase = "checkpoint"
                break
            time.sleep(0.002 if at_checkpoint else 0.05)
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
            "| kill | after s | doing | checkpoints/last | workers left after 5 s |",
            "|---|---|---|---|---|",
        ]
        for e in ft["events"]:
            lines.append(
                f"| {e['kill']} | {e['after_s']} | {e['phase']} | {e['checkpoint']} | "
                f"{e['workers_left_after_5s']} |"
            )
        good = [e for e in ft["events"] if e["checkpoint"] in ("complete", "none")]
        faults += len(ft["events"])
        survived += len(good) if ft["iterations"] else 0
        lost += abs(ft["reference_rows"] - ft["rows"])
        lines += [
            f"reruns with --resume=true: {ft['reruns']}, all succeeded; metrics rows {ft['rows']} "
            f"(reference {ft['reference_rows']}), iterations each once and as the reference: "
            f"{ft['iterations']}; final eval success {ft['final_success']:.2f} vs reference "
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
