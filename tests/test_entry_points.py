"""Every console script the distribution declares exists, imports and answers `--help`."""

import importlib
from importlib.metadata import distribution

import pytest
from helpers import run_cli

SCRIPTS = sorted(
    (ep.name, ep.value)
    for ep in distribution("lerobot_policy_sodp").entry_points
    if ep.group == "console_scripts"
)


def test_the_distribution_declares_its_commands():
    names = [name for name, _ in SCRIPTS]
    assert names == [
        "lerobot-sodp-collect",
        "lerobot-sodp-convert",
        "lerobot-sodp-finetune",
        "lerobot-sodp-train",
    ]


@pytest.mark.parametrize(("name", "target"), SCRIPTS, ids=[name for name, _ in SCRIPTS])
def test_console_script_imports_and_prints_its_help(name, target):
    module, _, attr = target.partition(":")
    assert callable(getattr(importlib.import_module(module), attr))
    res = run_cli([name, "--help"], timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "usage" in res.stdout.lower() and "Traceback" not in res.stderr
