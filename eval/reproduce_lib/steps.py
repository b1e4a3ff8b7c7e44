"""Cached, dependency-ordered subprocess steps with a small core budget.

Each step owns one folder `<work>/steps/<name>/` holding `cmd.txt`, `log.txt`, the command's outputs (under
`out/` by convention) and, written last, `done.json` with its command and wall time. A step whose `done.json`
exists is skipped on a rerun, unless its command changed (a preset edited since) or one of its dependencies
had to run again (its inputs changed); a folder without `done.json` is a crashed or interrupted attempt and is
removed before the step runs again, so every CLI sees a fresh output folder (lerobot-train and the fine-tuner
refuse existing ones).
"""

from __future__ import annotations

import datetime
import json
import os
import shlex
import shutil
import signal
import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

DONE = "done.json"


@dataclass
class Step:
    """One CLI call. `slots` is how many cores it occupies; `prepare(folder)` runs just before the command."""

    name: str
    cmd: list[str]
    deps: tuple[str, ...] = ()
    slots: int = 1
    env: dict[str, str] = field(default_factory=dict)
    prepare: Callable[[Path], None] | None = None
    meta: dict = field(default_factory=dict)


def step_dir(work: Path, name: str) -> Path:
    return Path(work) / "steps" / name


def read_done(work: Path, name: str) -> dict | None:
    path = step_dir(work, name) / DONE
    return json.loads(path.read_text()) if path.exists() else None


def is_cached(work: Path, step: Step, status: dict[str, str]) -> bool:
    """Finished with the same command, and every dependency cached too (none re-ran in this invocation)."""
    done = read_done(work, step.name)
    return (
        done is not None and done.get("cmd") == step.cmd and all(status.get(d) == "cached" for d in step.deps)
    )


def _write_done(folder: Path, step: Step, wall_s: float) -> None:
    record = {
        "name": step.name,
        "cmd": step.cmd,
        "wall_s": round(wall_s, 2),
        "finished": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }
    tmp = folder / (DONE + ".tmp")
    tmp.write_text(json.dumps(record, indent=2) + "\n")
    os.replace(tmp, folder / DONE)


def _fresh_folder(work: Path, name: str) -> Path:
    folder = step_dir(work, name)
    steps_root = (Path(work) / "steps").resolve()
    if folder.exists():
        if folder.resolve().parent != steps_root:  # never delete anything outside <work>/steps/
            raise RuntimeError(f"refusing to remove {folder}: not directly under {steps_root}")
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    return folder


def _tail(path: Path, n: int = 25) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return "(no log)"


def _in_dependency_order(steps: list[Step]) -> list[Step]:
    """The list order, except that a step comes after its dependencies (for the dry run's cache view)."""
    by_name = {s.name: s for s in steps}
    seen: set[str] = set()
    ordered: list[Step] = []

    def visit(s: Step, trail: tuple[str, ...]) -> None:
        if s.name in seen:
            return
        if s.name in trail:
            raise ValueError(f"dependency cycle through {s.name}")
        for d in s.deps:
            visit(by_name[d], (*trail, s.name))
        seen.add(s.name)
        ordered.append(s)

    for s in steps:
        visit(s, ())
    return ordered


def run_steps(
    steps: list[Step],
    work: Path,
    slots: int,
    *,
    dry_run: bool = False,
    cwd: Path | None = None,
    poll_s: float = 0.5,
    log: Callable[[str], None] = print,
) -> dict[str, str]:
    """Run `steps` (in list order as priority) as their dependencies finish, at most `slots` cores at once.

    Returns name -> 'cached' | 'done' | 'failed' | 'skipped' (a dependency failed) | 'dry_run'. A ready
    step that does not fit in the free cores blocks the steps after it (no back-filling), so a two-core
    pre-training on the critical path is not starved by a stream of one-core steps.
    """
    names = [s.name for s in steps]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise ValueError(f"duplicate step names {dup}")
    known = set(names)
    for s in steps:
        bad = [d for d in s.deps if d not in known]
        if bad:
            raise ValueError(f"step {s.name} depends on unknown steps {bad}")
    status: dict[str, str] = {}
    if dry_run:
        for s in _in_dependency_order(steps):
            cached = is_cached(work, s, status)
            status[s.name] = "cached" if cached else "dry_run"
            log(f"[{'cached' if cached else 'run'}] {s.name} (cores {s.slots})\n    {shlex.join(s.cmd)}")
        return status

    pending = list(steps)
    running: dict[str, tuple[subprocess.Popen, float, object, Step]] = {}
    ok = ("cached", "done")
    previous_sigterm = None
    if threading.current_thread() is threading.main_thread():
        # SIGTERM (a job scheduler, `kill`) stops the running steps like Ctrl-C instead of orphaning them
        previous_sigterm = signal.signal(signal.SIGTERM, _interrupt)
    try:
        while pending or running:
            free = slots - sum(min(r[3].slots, slots) for r in running.values())
            blocked = False  # a ready step did not fit: start nothing after it (still resolve cached ones)
            for s in list(pending):
                if any(status.get(d) in ("failed", "skipped") for d in s.deps):
                    status[s.name] = "skipped"
                    pending.remove(s)
                    log(f"[skipped] {s.name}: a dependency failed")
                    continue
                if not all(status.get(d) in ok for d in s.deps):
                    continue
                if is_cached(work, s, status):
                    status[s.name] = "cached"
                    pending.remove(s)
                    log(f"[cached] {s.name}")
                    continue
                need = min(s.slots, slots)
                if blocked or need > free:
                    blocked = True
                    continue
                if read_done(work, s.name) is not None:
                    log(f"[stale] {s.name}: its command or an input changed since it finished; redoing it")
                folder = _fresh_folder(work, s.name)
                (folder / "cmd.txt").write_text(shlex.join(s.cmd) + "\n")
                if s.prepare is not None:
                    s.prepare(folder)
                fh = open(folder / "log.txt", "w")  # noqa: SIM115 (closed when the process ends)
                proc = subprocess.Popen(
                    s.cmd, stdout=fh, stderr=subprocess.STDOUT, env={**os.environ, **s.env}, cwd=cwd
                )
                running[s.name] = (proc, time.monotonic(), fh, s)
                pending.remove(s)
                free -= need
                log(f"[start] {s.name} (cores {need}; {len(pending)} waiting)")
            finished = False
            for name, (proc, t0, fh, s) in list(running.items()):
                code = proc.poll()
                if code is None:
                    continue
                finished = True
                fh.close()
                del running[name]
                wall = time.monotonic() - t0
                folder = step_dir(work, name)
                if code == 0:
                    _write_done(folder, s, wall)
                    status[name] = "done"
                    log(f"[done] {name} in {wall / 60:.1f} min")
                else:
                    status[name] = "failed"
                    log(f"[FAILED] {name} (exit {code}) after {wall / 60:.1f} min; {folder / 'log.txt'}:")
                    log(_tail(folder / "log.txt"))
            if running and not finished:
                time.sleep(poll_s)
            elif not running and pending and not finished:
                # nothing runs and nothing could start: only steps blocked by failed/missing deps remain
                for s in pending:
                    status[s.name] = "skipped"
                    log(f"[skipped] {s.name}: dependencies not met")
                pending.clear()
    except KeyboardInterrupt:
        for name, (proc, *_) in running.items():
            log(f"[interrupted] stopping {name} (pid {proc.pid})")
            proc.terminate()
        for proc, _, fh, _ in running.values():
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
            fh.close()
        raise
    finally:
        if previous_sigterm is not None:
            signal.signal(signal.SIGTERM, previous_sigterm)
    return status


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt(f"signal {signum}")
