"""Where a dataset-writing CLI puts its LeRobotDataset: fields shared by lerobot-sodp-convert and -collect."""

from dataclasses import dataclass
from pathlib import Path


@dataclass
class DatasetOutputConfig:
    # Dataset id (LeRobot repo_id, e.g. local/mt10_sub_optimal, or user/name for the Hub).
    repo_id: str = "local/sodp_dataset"
    # Dataset folder; unset = $HF_LEROBOT_HOME/<repo_id>. Never overwritten unless --overwrite=true.
    root: Path | None = None
    # Replace existing outputs.
    overwrite: bool = False
    # Push the dataset to the Hugging Face Hub as --repo_id with LeRobot's push_to_hub (adds the v3.0 tag).
    push_to_hub: bool = False
    # With --push_to_hub: make the Hub repo private.
    private: bool = False
    # Show progress bars.
    progress: bool = True

    def output_root(self) -> Path:
        if self.root is not None:
            return Path(self.root)
        from lerobot.utils.constants import HF_LEROBOT_HOME

        return Path(HF_LEROBOT_HOME) / self.repo_id
