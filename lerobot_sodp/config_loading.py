"""`PreTrainedConfig.from_pretrained` without the temporary file it leaves behind.

LeRobot 0.6 writes the checkpoint's config.json, minus its `type`, to a `NamedTemporaryFile(delete=False)`
for draccus to parse and never removes it: one stray `/tmp/*.json` per call. Our commands load configs
through `load_policy_config`, which points `tempfile` at a private folder for the call and deletes it.
"""

from __future__ import annotations

import tempfile
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

from lerobot.configs.policies import PreTrainedConfig


@contextmanager
def private_tempdir() -> Iterator[None]:
    """`tempfile`'s default folder is a fresh one, removed with what was written to it, for the block."""
    saved = tempfile.tempdir
    with tempfile.TemporaryDirectory(prefix="lerobot_sodp_") as folder:
        tempfile.tempdir = folder
        try:
            yield
        finally:
            tempfile.tempdir = saved


def load_policy_config(path: str | Path, cli_overrides: Sequence[str] = (), **kwargs) -> PreTrainedConfig:
    with private_tempdir():
        return PreTrainedConfig.from_pretrained(path, cli_overrides=list(cli_overrides), **kwargs)
