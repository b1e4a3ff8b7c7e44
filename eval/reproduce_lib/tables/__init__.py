"""The reproduction's tables, one module each, and how a set of them becomes one plan.

`TABLES` is the only list of them: `--tables` is checked against it, a plan adds each requested table's
steps in its order (so it is also the priority: the main table first, the forgetting evaluations last), and
the report shows the tables' sections in the same order.
"""

from __future__ import annotations

from pathlib import Path

from eval.reproduce_lib.plan import Plan
from eval.reproduce_lib.presets import Preset
from eval.reproduce_lib.tables import adroit, forgetting, lambdas, main, multitask, quality, transfer
from eval.reproduce_lib.tables.base import Table

TABLES: dict[str, Table] = {
    t.name: t
    for t in (
        main.TABLE,
        quality.TABLE,
        lambdas.TABLE,
        transfer.TABLE,
        adroit.TABLE,
        multitask.TABLE,
        forgetting.TABLE,
    )
}
# Always in a plan and a report; its entry is the top level of results.json.
MAIN = TABLES["main"]
EXTRA_TABLES = tuple(t for t in TABLES.values() if t is not MAIN)


def build_plan(preset: Preset, tables: tuple[str, ...], work: Path) -> Plan:
    """All steps of the requested tables (the main table's always), in priority order."""
    unknown = [t for t in tables if t not in TABLES]
    if unknown:
        raise ValueError(f"--tables: unknown {unknown}; choose from {','.join(TABLES)}")
    plan = Plan(preset, tables, Path(work))
    for table in TABLES.values():
        if table is MAIN or table.name in tables:
            table.add_steps(plan)
    return plan
