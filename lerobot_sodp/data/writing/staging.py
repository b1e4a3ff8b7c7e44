"""Outputs are written whole into a hidden sibling folder and moved into place with renames.

A process killed mid-write (SIGKILL, OOM, power) leaves only that sibling, `.<name>.tmp-<pid>-<id>`: never a
half-written output. The next writer of the same output removes the siblings whose process is gone, so a
rerun with the same flags needs no `--overwrite` and leaves no litter.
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


def remove_stale_staging(target: Path) -> list[Path]:
    """Remove `target`'s staging siblings whose writing process no longer runs; return them."""
    target = Path(target)
    removed = []
    for path in target.parent.glob(f".{glob.escape(target.name)}.*-*-*"):
        kind_pid = path.name[len(target.name) + 2 :].split("-")
        if len(kind_pid) != 3 or not kind_pid[1].isdigit():
            continue
        pid = int(kind_pid[1])
        if pid != os.getpid() and not _alive(pid):
            shutil.rmtree(path, ignore_errors=True) if path.is_dir() else path.unlink(missing_ok=True)
            removed.append(path)
    return removed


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
