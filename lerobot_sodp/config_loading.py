"""`PreTrainedConfig.from_pretrained` without the temporary file it leaves behind; a checkpoint's raw config.

LeRobot 0.6 writes the checkpoint's config.json, minus its `type`, to a `NamedTemporaryFile(delete=False)`
for draccus to parse and never removes it: one stray `/tmp/*.json` per call. Our commands load configs
through `load_policy_config`, which points `tempfile` at a private folder for the call and deletes it.
`stored_config` reads the config.json of a local folder or a Hub id as stored, to compare its features.
"""

from __future__ import annotations

import json
import os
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


def stored_config(
    name_or_path: str | Path,
    *,
    revision: str | None = None,
    cache_dir: str | Path | None = None,
    force_download: bool = False,
    token: str | bool | None = None,
    local_files_only: bool = False,
    **_,
) -> dict | None:
    """The config.json of a checkpoint folder or Hub id (from the HF cache when offline), as stored; None
    where there is none to read, so LeRobot's own loading reports a missing checkpoint as it does."""
    if os.path.isdir(name_or_path):
        path = Path(name_or_path) / "config.json"
        return json.loads(path.read_text()) if path.is_file() else None
    from huggingface_hub import hf_hub_download
    from huggingface_hub.errors import EntryNotFoundError, HFValidationError

    try:
        path = hf_hub_download(
            repo_id=str(name_or_path),
            filename="config.json",
            revision=revision,
            cache_dir=cache_dir,
            force_download=force_download,
            token=token,
            local_files_only=local_files_only,
        )
    except (OSError, EntryNotFoundError, HFValidationError):  # not a repo id, not cached offline, no file
        return None
    return json.loads(Path(path).read_text())
