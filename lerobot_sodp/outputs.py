"""The one check every writer of ours makes before any work: an output that is there already is refused.

The refusal names the path and the flag that allows it, so a rerun with the same command tells the user
what to change instead of replacing a finished result or failing late. It is an `ExistingOutputError`, a
`UsageError` that our console scripts print as one line.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from lerobot_sodp.cli_errors import ExistingOutputError

OVERWRITE_FLAG = "--overwrite=true"


def is_taken(path: Path, empty_dir_ok: bool = False) -> bool:
    """Whether `path` holds something a write would replace (an empty folder is free if `empty_dir_ok`)."""
    path = Path(path)
    if empty_dir_ok and path.is_dir() and not path.is_symlink():
        return any(path.iterdir())
    return path.exists() or path.is_symlink()


def refuse_existing(
    paths: Path | Iterable[Path],
    *,
    overwrite: bool = False,
    flag: str = OVERWRITE_FLAG,
    to: str = "replace it",
    alternative: str | None = None,
    label: str = "",
    empty_dir_ok: bool = False,
) -> None:
    """Raise `ExistingOutputError` for the first of `paths` that is taken, unless `overwrite`.

    The message reads `<label><path> already exists; pass <flag> to <to>[ or <alternative>]` (with
    `empty_dir_ok`: `... exists and is not empty; ...`)."""
    if overwrite:
        return
    for path in [Path(paths)] if isinstance(paths, str | Path) else [Path(p) for p in paths]:
        if is_taken(path, empty_dir_ok):
            state = "exists and is not empty" if empty_dir_ok else "already exists"
            other = f" or {alternative}" if alternative else ""
            raise ExistingOutputError(f"{label}{path} {state}; pass {flag} to {to}{other}")
