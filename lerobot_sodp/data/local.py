"""A dataset root that should hold a local LeRobotDataset, checked before LeRobot turns its absence into a Hub
lookup (offline: an `OfflineModeIsEnabled` error about the Hub, hundreds of lines below the real cause)."""

from __future__ import annotations

from pathlib import Path

from lerobot_sodp.cli_errors import UsageError


class MissingDatasetError(UsageError, FileNotFoundError):
    """`--dataset.root` (or another root flag) names a folder without a LeRobotDataset."""


def hub_reachable() -> bool:
    import huggingface_hub.constants

    return not huggingface_hub.constants.HF_HUB_OFFLINE


def require_local_dataset(root: str | Path | None, repo_id: str, flag: str = "--dataset.root") -> None:
    """Raise MissingDatasetError when `root` has no `meta/info.json` and the dataset cannot come from the Hub
    either: a `local/...` id, or the Hub offline. A Hub id with the Hub reachable is LeRobot's to download."""
    if root is None:
        return
    info = Path(root) / "meta" / "info.json"
    if info.is_file() or (hub_reachable() and not repo_id.startswith("local/")):
        return
    nested = sorted(Path(root).glob("*/meta/info.json")) if Path(root).is_dir() else []
    hint = f" (did you mean {flag}={nested[0].parent.parent}?)" if nested else ""
    raise MissingDatasetError(
        f"{flag}={root}: no dataset there ({info} not found){hint}. Write one with lerobot-sodp-convert or "
        f"lerobot-sodp-collect --root={root}, or point {flag} at a folder holding meta/info.json."
    )
