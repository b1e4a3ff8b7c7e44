"""Hub round trip for our datasets, done the LeRobot / huggingface_hub way.

Push: `LeRobotDataset.push_to_hub` (uploads the folder, writes LeRobot's card, tags the `v3.0` codebase
version so `LeRobotDataset(repo_id)` finds it). Pull: `huggingface_hub.snapshot_download` at that tag,
which also works offline (`HF_HUB_OFFLINE=1`) from the local Hub cache; pass the returned folder as
`root=` / `--dataset.root=`.
"""

from __future__ import annotations

from pathlib import Path

from huggingface_hub import snapshot_download
from huggingface_hub.utils import DEFAULT_IGNORE_PATTERNS, filter_repo_objects
from lerobot.datasets.dataset_metadata import CODEBASE_VERSION

# What LeRobotDataset.push_to_hub leaves out of the upload (temporary PNG frames).
PUSH_IGNORE_PATTERNS = ["images/"]


def upload_file_list(root: str | Path) -> list[str]:
    """Relative paths that `push_to_hub` would upload from `root`, filtered as `upload_folder` filters."""
    root = Path(root)
    files = sorted(p.relative_to(root).as_posix() for p in root.glob("**/*") if p.is_file())
    return list(filter_repo_objects(files, ignore_patterns=PUSH_IGNORE_PATTERNS + DEFAULT_IGNORE_PATTERNS))


def required_files(root: str | Path) -> list[str]:
    """Files LeRobotDataset must find to read the dataset at `root`: metadata plus every data file."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata("local/check", root=root)
    needed = {"meta/info.json", "meta/stats.json", "meta/tasks.parquet"}
    needed |= {p.relative_to(root).as_posix() for p in (Path(root) / "meta/episodes").glob("*/*.parquet")}
    for ep in range(meta.total_episodes):
        needed.add(meta.get_data_file_path(ep).as_posix())
    return sorted(needed)


def push_dataset(
    repo_id: str,
    root: str | Path,
    *,
    private: bool = False,
    tags: list[str] | None = None,
    description: str = "",
) -> None:
    """Push the dataset at `root` to the Hub as `repo_id` with LeRobot's own push (card + version tag)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    missing = sorted(set(required_files(root)) - set(upload_file_list(root)))
    if missing:
        raise RuntimeError(f"{root}: these files needed to read the dataset would not be uploaded: {missing}")
    dataset = LeRobotDataset(repo_id, root=root)
    dataset.push_to_hub(tags=tags, private=private, tag_version=True, dataset_description=description)


def pull_dataset(repo_id: str, revision: str = CODEBASE_VERSION, cache_dir: str | Path | None = None) -> Path:
    """Local folder of Hub dataset `repo_id` at `revision` (the LeRobot version tag by default).

    Downloads into the Hugging Face cache, or with `HF_HUB_OFFLINE=1` resolves the cached snapshot.
    """
    return Path(snapshot_download(repo_id, repo_type="dataset", revision=revision, cache_dir=cache_dir))
