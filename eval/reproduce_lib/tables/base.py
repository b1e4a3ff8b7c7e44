"""What a reproduction table is: the steps it adds to a plan, what it reads back from them, and how the
report shows it. Each table module defines one (`TABLE`); `tables/__init__.py` lists them."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

from eval.reproduce_lib.plan import Plan


def _no_figures(data: dict, out_dir: Path) -> list[Path]:
    return []


@dataclass(frozen=True)
class Table:
    """`add_steps(plan)` adds the table's steps after those of the tables before it (the registry's order is
    the plan's priority and the report's order); `collect(plan)` reads the finished ones into a JSON-able
    dict, the table's entry in results.json; `render(data, settings)` turns that dict into report.md lines,
    reading nothing else (a report renders again from results.json alone); `figures(data, out_dir)` draws
    the PNGs the lines link to. `settings` is results.json's preset settings as attributes."""

    name: str
    add_steps: Callable[[Plan], None]
    collect: Callable[[Plan], dict]
    render: Callable[[dict, SimpleNamespace], list[str]]
    figures: Callable[[dict, Path], list[Path]] = _no_figures
