"""Every console script the distribution declares exists and points at a callable (`--help` of each one:
tests/test_cli_usage.py)."""

import importlib
from importlib.metadata import distribution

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
    for name, target in SCRIPTS:
        module, _, attr = target.partition(":")
        assert callable(getattr(importlib.import_module(module), attr)), name
