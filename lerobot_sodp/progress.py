"""Progress for long loops: a tqdm bar on a terminal, plain periodic log lines otherwise.

A bar redraws itself with carriage returns; written to a log file that is one unreadable line (or
thousands), so when stderr is not a terminal `progress` logs `<desc>: n/total (postfix)` at most every
tenth of the run and at the end. `LEROBOT_SODP_PROGRESS=bar|lines` forces either.
"""

from __future__ import annotations

import logging
import os
import sys

from tqdm import tqdm

logger = logging.getLogger("lerobot_sodp.progress")
MODE_ENV = "LEROBOT_SODP_PROGRESS"
LINES_PER_RUN = 10


def interactive() -> bool:
    mode = os.environ.get(MODE_ENV, "").strip().lower()
    if mode in ("bar", "lines"):
        return mode == "bar"
    return sys.stderr.isatty()


class LineProgress:
    """tqdm's update / set_postfix / close / n, written as log lines at every tenth of `total`."""

    def __init__(self, iterable=None, total: int | None = None, desc: str = "", unit: str = "it"):
        self.iterable = iterable
        if total is None and iterable is not None and hasattr(iterable, "__len__"):
            total = len(iterable)
        self.total, self.desc, self.unit = total, desc, unit
        self.n = 0
        self.postfix = ""
        self._next = self._step()
        self._emitted = 0
        self._closed = False

    def _step(self) -> int:
        if not self.total:
            return self.n + 1
        return self.n + max(1, -(-self.total // LINES_PER_RUN))

    def __iter__(self):
        for item in self.iterable:
            yield item
            self.update(1)
        self.close()

    def update(self, n: int = 1) -> None:
        self.n += n
        if self.n >= self._next:
            self._emit()
            self._next = self._step()

    def set_postfix(self, ordered_dict=None, refresh: bool = True, **kwargs) -> None:
        items = {**(ordered_dict or {}), **kwargs}
        self.postfix = ", ".join(f"{k}={v}" for k, v in items.items())

    def _emit(self) -> None:
        total = f"/{self.total}" if self.total else ""
        postfix = f" ({self.postfix})" if self.postfix else ""
        logger.info(f"{self.desc}: {self.n}{total} {self.unit}{postfix}")
        self._emitted = self.n

    def close(self) -> None:
        if not self._closed and self.n != self._emitted:
            self._emit()  # the final count, when the last tenth did not end on it
        self._closed = True


def progress(iterable=None, *, total: int | None = None, desc: str = "", unit: str = "it", disable=False):
    """A tqdm bar when interactive, else a LineProgress; `disable` turns either off."""
    if disable:
        return tqdm(iterable, total=total, desc=desc, unit=unit, disable=True)
    if interactive():
        return tqdm(iterable, total=total, desc=desc, unit=unit)
    return LineProgress(iterable, total=total, desc=desc, unit=unit)
