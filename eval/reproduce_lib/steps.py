"""Cached, dependency-ordered subprocess steps with a small core budget.

Each step owns one folder `<work>/steps/<name>/` holding `cmd.txt`, `log.txt`, the command's outputs (under
`out/` by convention) and, written last, `done.json` with its command, config hash and wall time (over every
invocation a resumable step took). A step is finished when its work folder or the committed ledger
(`ledger.py`) holds a `done.json` with the step's current config hash (its command and its dependencies'
hashes): an edited preset makes that step and everything downstream of it stale. A finished step is skipped
(restored from the ledger into the work folder when only the ledger has it); a folder without `done.json` is a
crashed or interrupted attempt and is removed before the step runs again, so every CLI sees a fresh output
folder (lerobot-train and the fine-tuner refuse existing ones); a resumable step's is continued instead. A
finished step whose outputs a pending dependent reads (`provides`) are gone (a fresh clone has only the
ledger) runs again first. Commands run through an executor (`executors.py`): local subprocesses or Ray tasks.
"""

from __future__ import annotations

import csv
import json
import shlex
import shutil
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from eval.reproduce_lib.executors import LocalExecutor
from eval.reproduce_lib.ledger import Ledger, config_hash, done_record
from eval.runs import REPO_ROOT

DONE = "done.json"
# A running resumable step's wall time so far, rewritten at every poll, so that a run a session's end stops
# and a later invocation continues is timed over all its invocations (less the last poll interval of each
# stopped one).
ELAPSED = "elapsed.json"
# Written into a rebuilt step's work folder when its rerun did not reproduce the ledger's kept outputs.
REBUILT_DIFFERS = "rebuilt_differs.json"
VOLATILE_SUFFIXES = ("_per_s",)


@dataclass
class Step:
    """One CLI call. `slots` is how many cores it occupies (`gpus`: how many GPUs, for Ray); `prepare(folder)`
    runs just before the command and `summarize(folder)` just after it succeeds (it writes compact files for
    the ledger). `keep`: paths under the step folder the ledger commits; `provides`: paths its dependents
    read, whose absence makes a finished step run again when a dependent still has to run. `resumable`: the
    command continues what an interrupted run of the same command left in its folder (a SAC run with
    `--resume=true`), so that folder is kept instead of emptied. `continue_cmd(folder)`: for a resumable step
    whose own command cannot continue a run (lerobot-train resumes from the run's saved config, not from
    its first flags), the command that continues the interrupted run in `folder`, or None when that run
    saved nothing to continue from (the step then starts again in an emptied folder)."""

    name: str
    cmd: list[str]
    deps: tuple[str, ...] = ()
    slots: int = 1
    env: dict[str, str] = field(default_factory=dict)
    prepare: Callable[[Path], None] | None = None
    meta: dict = field(default_factory=dict)
    gpus: float = 0.0
    keep: tuple[str, ...] = ()
    provides: tuple[str, ...] = ()
    summarize: Callable[[Path], None] | None = None
    resumable: bool = False
    continue_cmd: Callable[[Path], list[str] | None] | None = None


def step_dir(work: Path, name: str) -> Path:
    return Path(work) / "steps" / name


def read_done(work: Path, name: str) -> dict | None:
    path = step_dir(work, name) / DONE
    return json.loads(path.read_text()) if path.exists() else None


def _fresh_folder(work: Path, name: str) -> Path:
    folder = step_dir(work, name)
    steps_root = (Path(work) / "steps").resolve()
    if folder.exists():
        if folder.resolve().parent != steps_root:  # never delete anything outside <work>/steps/
            raise RuntimeError(f"refusing to remove {folder}: not directly under {steps_root}")
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    return folder


def _interrupted_run_of(step: Step, work: Path) -> bool:
    """A resumable step's folder holds an unfinished run of this very command."""
    folder = step_dir(work, step.name)
    cmd_file = folder / "cmd.txt"
    return (
        step.resumable
        and read_done(work, step.name) is None
        and cmd_file.is_file()
        and cmd_file.read_text() == shlex.join(step.cmd) + "\n"
    )


def _start_folder(step: Step, work: Path, log: Callable[[str], None]) -> tuple[Path, list[str]]:
    """The folder a step runs in and the command that runs there: its interrupted run's, continued, or an
    emptied one and the step's own command."""
    if _interrupted_run_of(step, work):
        folder = step_dir(work, step.name)
        cmd = step.cmd if step.continue_cmd is None else step.continue_cmd(folder)
        if cmd is not None:
            log(f"[resume] {step.name}: continuing the interrupted run in {folder}")
            return folder, cmd
        log(f"[restart] {step.name}: its interrupted run saved nothing to continue from")
    return _fresh_folder(work, step.name), step.cmd


def _elapsed_before(folder: Path) -> tuple[float, int]:
    """Wall seconds and invocations of the earlier, stopped runs a continued step goes on from."""
    try:
        record = json.loads((folder / ELAPSED).read_text())
        return float(record["wall_s"]), int(record["invocations"])
    except (OSError, ValueError, KeyError, TypeError):
        return 0.0, 0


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


def step_hashes(steps: list[Step], work: Path) -> dict[str, str]:
    """name -> config hash, with the work folder, the environment's scripts and the repository as placeholders
    in the commands (a venv elsewhere reads as the repository's own .venv)."""
    work = Path(work)
    anchors = [
        (str(work.resolve()), "<work>"),
        (str(work), "<work>"),
        (str(Path(sys.executable).parent), "<repo>/.venv/bin"),
        (str(REPO_ROOT), "<repo>"),
    ]
    hashes: dict[str, str] = {}
    for s in _in_dependency_order(steps):
        hashes[s.name] = config_hash(s.cmd, [hashes[d] for d in s.deps], anchors)
    return hashes


def _finished_where(
    work: Path, step: Step, digest: str, ledger: Ledger | None, finished: dict[str, str]
) -> str | None:
    """'work' or 'ledger' when the step finished with this config hash there; None otherwise. A work
    done.json without a hash (written before hashes existed) counts when its command matches and every
    dependency is finished too."""
    done = read_done(work, step.name)
    if done is not None:
        if done.get("hash") == digest:
            return "work"
        if "hash" not in done and done.get("cmd") == step.cmd and all(d in finished for d in step.deps):
            return "work"
    if ledger is not None and ledger.has(step.name, digest):
        return "ledger"
    return None


def _has_outputs(root: Path, step: Step) -> bool:
    return all((root / rel).exists() for rel in step.provides)


def _plan_state(steps, work, ledger, hashes):
    """(where each finished step is, the finished steps a pending dependent needs run again)."""
    by_name = {s.name: s for s in steps}
    where: dict[str, str] = {}
    for s in _in_dependency_order(steps):
        place = _finished_where(work, s, hashes[s.name], ledger, where)
        if place:
            where[s.name] = place

    def outputs_there(name: str) -> bool:
        step = by_name[name]
        if where[name] == "work":
            return _has_outputs(step_dir(work, name), step)
        return _has_outputs(ledger.folder(name), step)

    rebuild: set[str] = set()
    todo = [s for s in steps if s.name not in where]
    while todo:
        for d in todo.pop().deps:
            if d in where and d not in rebuild and not outputs_there(d):
                rebuild.add(d)
                todo.append(by_name[d])
    return where, rebuild


def _sync_ledger(steps, work, ledger, hashes, where, log) -> None:
    """Restore the steps finished only in the ledger into the work folder; record into the ledger the steps
    finished only in the work folder (a run started before the ledger, or without one)."""
    if ledger is None:
        return
    for s in _in_dependency_order(steps):
        place = where.get(s.name)
        if place == "ledger":
            ledger.restore(s.name, step_dir(work, s.name))
            log(f"[restored] {s.name} from {ledger.folder(s.name)}")
        elif place == "work" and not ledger.has(s.name, hashes[s.name]):
            _seal(s, step_dir(work, s.name), {**read_done(work, s.name), "hash": hashes[s.name]}, ledger)
            log(f"[recorded] {s.name} into {ledger.folder(s.name)} (it had finished in the work folder)")


def sync_finished(steps: list[Step], work: Path, ledger: Ledger, log: Callable[[str], None] = print) -> None:
    """Bring the work folder and the ledger level without running anything: a report of a fresh clone's
    work folder then sees every step the ledger holds."""
    hashes = step_hashes(steps, Path(work))
    where, _ = _plan_state(steps, Path(work), ledger, hashes)
    _sync_ledger(steps, Path(work), ledger, hashes, where, log)


def run_steps(
    steps: list[Step],
    work: Path,
    slots: int,
    *,
    dry_run: bool = False,
    cwd: Path | None = None,
    poll_s: float = 0.5,
    log: Callable[[str], None] = print,
    ledger: Ledger | None = None,
    executor=None,
) -> dict[str, str]:
    """Run `steps` (in list order as priority) as their dependencies finish, at most `slots` cores at once.

    Returns name -> 'cached' | 'done' | 'rebuilt' (finished before, run again for a dependent) | 'failed' |
    'skipped' (a dependency failed) | 'dry_run'. A ready step that does not fit in the free cores blocks the
    steps after it (no back-filling), so a two-core pre-training on the critical path is not starved by a
    stream of one-core steps. With a `ledger`, every step that finishes (or was finished only in the work
    folder) is recorded there, and steps finished only in the ledger are restored from it.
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
    work = Path(work)
    hashes = step_hashes(steps, work)
    where, rebuild = _plan_state(steps, work, ledger, hashes)
    status: dict[str, str] = {}
    if dry_run:
        for s in _in_dependency_order(steps):
            state = "rebuild" if s.name in rebuild else "cached" if s.name in where else "run"
            status[s.name] = "cached" if state == "cached" else "dry_run"
            origin = f" (from the {where[s.name]})" if state == "cached" and ledger is not None else ""
            log(f"[{state}] {s.name}{origin} (cores {s.slots})\n    {shlex.join(s.cmd)}")
        return status

    _sync_ledger(steps, work, ledger, hashes, where, log)

    executor = executor or LocalExecutor()
    pending = list(steps)
    running: dict[str, tuple[object, float, Step]] = {}
    ok = ("cached", "done", "rebuilt")
    previous_sigterm = None
    if threading.current_thread() is threading.main_thread():
        # SIGTERM (a job scheduler, `kill`) stops the running steps like Ctrl-C instead of orphaning them
        previous_sigterm = signal.signal(signal.SIGTERM, _interrupt)
    try:
        while pending or running:
            free = slots - sum(min(r[2].slots, slots) for r in running.values())
            blocked = False  # a ready step did not fit: start nothing after it (still resolve cached ones)
            for s in list(pending):
                if any(status.get(d) in ("failed", "skipped") for d in s.deps):
                    status[s.name] = "skipped"
                    pending.remove(s)
                    log(f"[skipped] {s.name}: a dependency failed")
                    continue
                if s.name in where and s.name not in rebuild:
                    status[s.name] = "cached"
                    pending.remove(s)
                    log(f"[cached] {s.name}")
                    continue
                if not all(status.get(d) in ok for d in s.deps):
                    continue
                need = min(s.slots, slots)
                if blocked or need > free:
                    blocked = True
                    continue
                if s.name in rebuild:
                    log(f"[rebuild] {s.name}: a step to run reads outputs of it the ledger does not keep")
                elif read_done(work, s.name) is not None or (ledger and ledger.entry(s.name)):
                    log(f"[stale] {s.name}: its command or an input changed since it finished; redoing it")
                folder, cmd = _start_folder(s, work, log)
                before = _elapsed_before(folder)
                (folder / "cmd.txt").write_text(shlex.join(s.cmd) + "\n")
                if s.prepare is not None:
                    s.prepare(folder)
                handle = executor.start(cmd, s.env, cwd, folder / "log.txt", need, s.gpus)
                running[s.name] = (handle, time.monotonic(), s, before)
                pending.remove(s)
                free -= need
                log(f"[start] {s.name} (cores {need}; {len(pending)} waiting)")
            finished = False
            for name, (handle, t0, s, (wall_before, runs_before)) in list(running.items()):
                code = executor.poll(handle)
                folder = step_dir(work, name)
                wall = wall_before + time.monotonic() - t0
                if s.resumable:  # only a resumable step's folder outlives its run to be continued
                    _write_json(folder / ELAPSED, {"wall_s": round(wall, 2), "invocations": runs_before + 1})
                if code is None:
                    continue
                finished = True
                del running[name]
                if code == 0:
                    done = done_record(name, s.cmd, hashes[name], wall, invocations=runs_before + 1)
                    # a rebuilt step keeps its ledger entry: it ran again only for its outputs
                    _seal(s, folder, done, None if name in rebuild else ledger)
                    if name in rebuild:
                        status[name] = "rebuilt"
                        log(f"[rebuilt] {name} in {wall / 60:.1f} min (its ledger entry is kept as it was)")
                        differs = rebuilt_differences(s, folder, ledger)
                        if differs:
                            _write_json(folder / REBUILT_DIFFERS, {"differs_from_ledger": differs})
                            log(
                                f"[rebuilt] {name}: {', '.join(differs)} differ from the ledger's copy "
                                "(another CPU, precision or library build): its dependents read this rerun, "
                                "not the recorded run"
                            )
                    else:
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
        for name, (handle, *_) in running.items():
            log(f"[interrupted] stopping {name} ({executor.describe(handle)})")
            executor.stop(handle)
        raise
    finally:
        if previous_sigterm is not None:
            signal.signal(signal.SIGTERM, previous_sigterm)
    return status


def _seal(step: Step, folder: Path, done: dict, ledger: Ledger | None) -> None:
    """A finished step's compact files, then its done.json, then (with a ledger) its ledger entry."""
    if step.summarize is not None:
        step.summarize(folder)
    _write_json(folder / DONE, done)
    if ledger is not None:
        ledger.record(step.name, folder, step.keep, done, _message(ledger, step.name, done))


def _csv_without_volatile(path: Path) -> list[list[str]]:
    """A CSV's rows without its timing columns (names ending in VOLATILE_SUFFIXES), which no rerun repeats."""
    rows = list(csv.reader(path.read_text().splitlines()))
    if not rows:
        return rows
    stable = [i for i, name in enumerate(rows[0]) if not name.endswith(VOLATILE_SUFFIXES)]
    return [[row[i] for i in stable if i < len(row)] for row in rows]


def rebuilt_differences(step: Step, folder: Path, ledger: Ledger | None) -> list[str]:
    """The kept CSV and JSON files of a rebuilt step that its rerun did not reproduce (timing columns aside).

    A rerun repeats a run only on the same numerics: `--finetune.precision=auto` is bf16 on one CPU and fp32
    on another, so a fine-tune rebuilt elsewhere is a new run of the same config, and what its dependents
    measure is that run's, not the recorded one's."""
    if ledger is None:
        return []
    readers = {".csv": _csv_without_volatile, ".json": lambda path: json.loads(path.read_text())}
    differs = []
    for rel in step.keep:
        old, new = ledger.folder(step.name) / rel, folder / rel
        read = readers.get(old.suffix)
        if read is not None and old.is_file() and new.is_file() and read(old) != read(new):
            differs.append(rel)
    return differs


def _write_json(path: Path, record: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(record, indent=2) + "\n")
    tmp.replace(path)


def _message(ledger: Ledger, name: str, done: dict) -> str:
    return f"reproduce {ledger.root.parent.name}: {name} finished ({done.get('wall_s', 0) / 60:.1f} min)"


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def restore_finished(steps: list[Step], work: Path, ledger: Ledger) -> None:
    """Bring the ledger's finished steps into the work folder without running anything (--report_only)."""
    hashes = step_hashes(steps, work)
    where, _ = _plan_state(steps, work, ledger, hashes)
    _sync_ledger(steps, work, ledger, hashes, where, log=lambda _: None)
