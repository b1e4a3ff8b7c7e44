"""Where a dataset-writing CLI puts its LeRobotDataset: fields shared by lerobot-sodp-convert and -collect."""

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from lerobot_sodp.data.writing.writer import Episode, describe, write_dataset
from lerobot_sodp.outputs import refuse_existing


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

    def refuse_existing_root(self) -> Path:
        """The output root, refused before any work is done if it exists and --overwrite is not set."""
        root = self.output_root()
        refuse_existing(
            root, overwrite=self.overwrite, label="Output root ", alternative="choose another --root"
        )
        return root

    def write(
        self, episodes: Iterable[Episode], *, fps: int, features: dict, provenance: dict, **writer_kwargs
    ) -> Path:
        """Write the dataset (`write_dataset`) and, with --push_to_hub, push it; returns the root."""
        root = write_dataset(
            episodes,
            repo_id=self.repo_id,
            root=self.output_root(),
            fps=fps,
            features=features,
            overwrite=self.overwrite,
            provenance=provenance,
            **writer_kwargs,
        )
        if self.push_to_hub:
            from lerobot_sodp.data.writing.hub import push_dataset

            push_dataset(self.repo_id, root, private=self.private, description=describe(provenance))
        return root


def dataset_summary(root: Path, repo_id: str) -> str:
    """One line read back from the written dataset: episodes, frames, successful episodes, tasks, where."""
    import json

    import pyarrow as pa
    import pyarrow.parquet as pq

    from lerobot_sodp.constants import NEXT_SUCCESS

    info = json.loads((Path(root) / "meta" / "info.json").read_text())
    episodes, frames = info["total_episodes"], info["total_frames"]
    successes = "no success column"
    if NEXT_SUCCESS in info["features"]:
        # File by file, single-threaded: a scan of the folder (`pq.read_table(dir)`) leaves Arrow's
        # background scanner threads alive, which can abort the process at interpreter exit.
        files = sorted((Path(root) / "data").rglob("*.parquet"))
        columns = ["episode_index", NEXT_SUCCESS]
        table = pa.concat_tables(pq.ParquetFile(f).read(columns=columns, use_threads=False) for f in files)
        flags = [f[0] if isinstance(f, list) else f for f in table[NEXT_SUCCESS].to_pylist()]  # shape (1,)
        succeeded = {e for e, f in zip(table["episode_index"].to_pylist(), flags) if f}
        successes = f"{len(succeeded)} successful"
    return (
        f"Wrote {episodes} episodes ({successes}), {frames} frames, {info['total_tasks']} task(s) "
        f"to {root} (--dataset.repo_id={repo_id} --dataset.root={root})"
    )
