"""Probes of live processes from /proc: what the kill test and the memory benchmarks read of a run.

Every probe takes a pid and answers for a process that is gone without raising (an empty or zero answer),
except `rss_mb`, whose caller tells a finished run from a sample."""

from __future__ import annotations

import os
from pathlib import Path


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


def stat_fields(pid: int) -> list[str]:
    """/proc/<pid>/stat fields from the state on (field 3), or [] for a process that is gone."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (FileNotFoundError, ProcessLookupError):
        return []


def alive(pid: int) -> bool:
    """Running or sleeping: neither gone nor a zombie waiting to be reaped."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    fields = stat_fields(pid)
    return bool(fields) and fields[0] != "Z"


def cpu_ticks(pid: int) -> int:
    """User + system clock ticks `pid` has used so far."""
    fields = stat_fields(pid)
    return int(fields[11]) + int(fields[12]) if len(fields) > 12 else 0  # utime + stime


def switches(pid: int) -> int:
    """Context switches of `pid` so far: an env worker blocked waiting for its next command makes none, one
    that steps makes several per step (its IPC), however cheap the env's own CPU time."""
    try:
        lines = Path(f"/proc/{pid}/status").read_text().splitlines()
    except (FileNotFoundError, ProcessLookupError):
        return 0
    return sum(int(line.split()[1]) for line in lines if line.split(":")[0].endswith("ctxt_switches"))


def env_workers(pid: int) -> list[int]:
    """The async env workers of fine-tune process `pid`, oldest first: the forkserver's children (the
    forkserver is the child whose command line runs multiprocessing.forkserver)."""
    for child in descendants(pid):
        try:
            cmdline = Path(f"/proc/{child}/cmdline").read_bytes()
        except (FileNotFoundError, ProcessLookupError):
            continue
        if b"multiprocessing.forkserver" in cmdline:
            workers = [w for w in descendants(child) if stat_fields(w)]
            return sorted(workers, key=lambda w: int(stat_fields(w)[19]))  # field 22: start time
    return []


def rss_mb(pid: int) -> float:
    """Resident set size (VmRSS) in MB; raises FileNotFoundError once `pid` is gone."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0


def smaps_rollup_kb(pid: int) -> dict[str, int]:
    """/proc/<pid>/smaps_rollup as field -> kB (Rss, Pss, Private_Dirty, ...); {} for a process that is gone.
    Pss shares each page among the processes that map it, so the Pss of forked workers adds up."""
    try:
        lines = Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines()
    except (FileNotFoundError, ProcessLookupError):
        return {}
    fields = {}
    for line in lines:
        key, _, rest = line.partition(":")
        parts = rest.split()
        if len(parts) == 2 and parts[1] == "kB":
            fields[key] = int(parts[0])
    return fields


def pss_mb(pid: int) -> float:
    """Proportional set size in MB (0 for a process that is gone)."""
    return smaps_rollup_kb(pid).get("Pss", 0) / 1024
