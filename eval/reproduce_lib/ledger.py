"""The committed record of finished steps: any clone continues a reproduction where the last one stopped.

The work folder (`<results>/work/`, git-ignored) is where steps run and keep everything they write. The ledger
(`<results>/steps/<name>/`, committed) keeps, per finished step, what the report and later steps need and is
small: `done.json` (command, config hash, wall time), the tail of its log, and the step's `keep` paths
(evaluation summaries, metrics.csv, learning curves, and the few small artefacts later steps read, such as
the multi-task planner). A step whose ledger entry carries the step's current config hash is finished: it is
restored into the work folder from the ledger instead of running. A finished step whose dependents still
need outputs the ledger does not keep (`provides`, e.g. a fine-tuned checkpoint its evaluation reads) runs
again for them, and its ledger entry stays as it was.

The config hash covers the step's command (with the repository and work paths replaced by placeholders, so a
clone elsewhere computes the same hash) and the hashes of its dependencies: an edited preset changes the
hash of every step downstream of the edit. An entry without `done.json` is half-written (the copy was
interrupted) and is ignored.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import os
import shutil
import subprocess
import time
from collections.abc import Callable, Iterable
from pathlib import Path

DONE = "done.json"
LOG_TAIL = "log_tail.txt"
LOG_TAIL_LINES = 40


def config_hash(cmd: list[str], dep_hashes: Iterable[str], anchors: list[tuple[str, str]]) -> str:
    """sha256 of the command (each anchor path replaced by its placeholder) and the dependencies' hashes."""
    normalized = []
    for arg in cmd:
        for path, placeholder in anchors:
            arg = arg.replace(path, placeholder)
        normalized.append(arg)
    payload = json.dumps({"cmd": normalized, "deps": sorted(dep_hashes)})
    return hashlib.sha256(payload.encode()).hexdigest()[:20]


def _copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    if src.is_dir():
        shutil.copytree(src, dst, symlinks=False)
    else:
        shutil.copy2(src, dst)


def size_bytes(path: Path) -> int:
    """Bytes of every file under `path` (0 when it does not exist)."""
    if not path.exists():
        return 0
    return sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file())


class Ledger:
    """`root` is `<results>/steps`; with `commit`, each recorded entry is committed to the git repository
    that holds `root` (only the entry's own paths, so unrelated work in the tree is left alone)."""

    def __init__(self, root: Path, *, commit: bool = False, log: Callable[[str], None] = print):
        self.root = Path(root)
        self.commit = commit
        self.log = log

    def folder(self, name: str) -> Path:
        return self.root / name

    def entry(self, name: str) -> dict | None:
        """The finished entry of step `name` (None: absent or half-written)."""
        path = self.folder(name) / DONE
        try:
            return json.loads(path.read_text())
        except (OSError, ValueError):
            return None

    def has(self, name: str, digest: str) -> bool:
        entry = self.entry(name)
        return entry is not None and entry.get("hash") == digest

    def record(self, name: str, step_folder: Path, keep: Iterable[str], done: dict, message: str) -> Path:
        """Copy `keep` (paths relative to `step_folder`; missing ones are skipped) and the log tail into the
        entry, then write done.json last: an entry interrupted mid-copy has none and is redone."""
        target = self.folder(name)
        tmp = target.with_name(f".{name}.tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        for rel in keep:
            src = step_folder / rel
            if src.exists():
                _copy(src, tmp / rel)
        log = step_folder / "log.txt"
        if log.exists():
            lines = log.read_text(errors="replace").splitlines()[-LOG_TAIL_LINES:]
            (tmp / LOG_TAIL).write_text("\n".join(lines) + "\n")
        (tmp / DONE).write_text(json.dumps(done, indent=2) + "\n")
        if target.exists():
            shutil.rmtree(target)
        os.replace(tmp, target)
        if self.commit:
            commit_path(target, message, self.log)
        return target

    def restore(self, name: str, step_folder: Path) -> None:
        """Copy the entry back into a fresh work folder of the step (its done.json written last)."""
        source = self.folder(name)
        if step_folder.exists():
            shutil.rmtree(step_folder)
        step_folder.mkdir(parents=True)
        for item in source.iterdir():
            if item.name != DONE:
                _copy(item, step_folder / item.name)
        shutil.copy2(source / DONE, step_folder / DONE)


def commit_path(target: Path, message: str, log: Callable[[str], None] = print) -> None:
    """`git add` + `git commit -- <entry>`, retried while another git command holds the index lock."""
    try:
        top = subprocess.run(
            ["git", "-C", str(target), "rev-parse", "--show-toplevel"],
            capture_output=True, text=True, check=True,
        ).stdout.strip()  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        log(f"[ledger] {target} is not inside a git repository: recorded, not committed")
        return
    rel = os.path.relpath(target, top)
    for attempt in range(10):
        add = subprocess.run(["git", "-C", top, "add", "--", rel], capture_output=True, text=True)
        commit = add.returncode == 0 and subprocess.run(
            ["git", "-C", top, "commit", "-q", "-m", message, "--", rel], capture_output=True, text=True
        )
        if commit and commit.returncode == 0:
            return
        err = (commit.stderr if commit else add.stderr) or ""
        if "index.lock" not in err:
            log(f"[ledger] git commit of {rel} failed: {err.strip()[:300]}")
            return
        time.sleep(0.5 * (attempt + 1))
    log(f"[ledger] git commit of {rel} gave up: the index stayed locked")


def done_record(name: str, cmd: list[str], digest: str, wall_s: float, invocations: int = 1) -> dict:
    """A finished step's record; `wall_s` sums a continued run's invocations (counted when more than one)."""
    record = {
        "name": name,
        "cmd": cmd,
        "hash": digest,
        "wall_s": round(wall_s, 2),
        "finished": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }
    if invocations > 1:
        record["invocations"] = invocations
    return record
