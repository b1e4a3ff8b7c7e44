"""Outputs are written whole into a hidden sibling folder and moved into place with renames.

A process killed mid-write (SIGKILL, OOM, power) leaves only that sibling, `.<name>.tmp-<pid>-<id>`: never a
half-written output. The next writer of the same output removes the siblings whose process is gone, so a
rerun with the same flags needs no `--overwrite` and leaves no litter.

A set of files that must appear together beside other outputs (a SAC run's buffer, model and record) is
staged the same way, then committed in one rename of the staging folder to `.<name>.landing`; its files
are moved into place from there, the primary one last. A process killed while they move leaves the landing
folder, and the next writer finishes the move (`finish_landing`), so the set is never lost or half new.
"""

from __future__ import annotations

import glob
import os
import shutil
import uuid
from pathlib import Path


def staging_dir(target: Path, kind: str = "tmp") -> Path:
    """A fresh hidden sibling of `target` owned by this process (not created)."""
    target = Path(target)
    return target.parent / f".{target.name}.{kind}-{os.getpid()}-{uuid.uuid4().hex[:8]}"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def _writer_pid(path: Path, name: str | None) -> int | None:
    """The pid in a staging name `.<name>.<kind>-<pid>-<id>` (of `name`, or of any output if None)."""
    head, *pid_id = path.name.rsplit("-", 2)
    output, dot, kind = head[1:].rpartition(".")
    if not head.startswith(".") or not dot or not kind or len(pid_id) != 2 or not pid_id[0].isdigit():
        return None
    return int(pid_id[0]) if name is None or output == name else None


def _remove_stale(folder: Path, name: str | None, pattern: str) -> list[Path]:
    removed = []
    for path in sorted(folder.glob(pattern)):
        pid = _writer_pid(path, name)
        if pid is not None and pid != os.getpid() and not _alive(pid):
            if path.is_dir() and not path.is_symlink():
                shutil.rmtree(path, ignore_errors=True)
            else:
                path.unlink(missing_ok=True)
            removed.append(path)
    return removed


def remove_stale_staging(target: Path) -> list[Path]:
    """Remove `target`'s staging siblings whose writing process no longer runs; return them."""
    target = Path(target)
    return _remove_stale(target.parent, target.name, f".{glob.escape(target.name)}.*-*-*")


def remove_stale_staging_in(folder: Path) -> list[Path]:
    """Remove the staging folders of every output in `folder` whose writing process no longer runs (for
    outputs named as they are written, like one checkpoint per step); return them."""
    return _remove_stale(Path(folder), None, ".*.*-*-*")


def move_into_place(tmp: Path, target: Path) -> None:
    """Replace `target` (if any) by `tmp` with renames only: at every moment one whole version exists
    (the old one is renamed aside first, then removed)."""
    if target.exists():
        trash = staging_dir(target, "old")
        target.rename(trash)
        tmp.rename(target)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        tmp.rename(target)


def landing_dir(target: Path) -> Path:
    """Where the committed files of `target`'s output set wait to be moved beside it."""
    target = Path(target)
    return target.parent / f".{target.name}.landing"


def land(tmp: Path, landing: Path, last: str) -> None:
    """Move the files staged in `tmp` into `landing`'s parent as one set: renaming `tmp` to `landing`
    commits them; then `finish_landing`."""
    tmp.rename(landing)
    finish_landing(landing, last)


def finish_landing(landing: Path, last: str) -> bool:
    """Move each file of a committed `landing` folder into its parent, replacing what is there, and remove
    the folder; False if there is none. The old `last` (the primary output, which readers look for) goes
    first and the new one comes last, so while files move no primary output stands beside the other set's
    files."""
    if not landing.is_dir():
        return False
    dest = landing.parent
    names = sorted(p.name for p in landing.iterdir())
    if last in names:
        names.remove(last)
        names.append(last)
        (dest / last).unlink(missing_ok=True)
    for name in names:
        (landing / name).replace(dest / name)
    landing.rmdir()
    return True
