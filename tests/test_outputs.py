"""One refusal of an existing output: every writer names the path and the flag, and replaces nothing."""

from __future__ import annotations

import numpy as np
import pytest

from lerobot_sodp.cli_errors import ExistingOutputError, UsageError
from lerobot_sodp.data.collection.adroit_sac import write_dp3_zarr
from lerobot_sodp.data.writing.output import DatasetOutputConfig
from lerobot_sodp.data.writing.writer import Episode, write_dataset
from lerobot_sodp.outputs import refuse_existing


def test_the_message_names_the_first_taken_path_and_the_flag(tmp_path):
    free, taken = tmp_path / "free.npz", tmp_path / "taken.npz"
    taken.write_text("old")
    refuse_existing(free)  # nothing there: no error
    with pytest.raises(ExistingOutputError) as exc:
        refuse_existing([free, taken, tmp_path])
    assert str(exc.value) == f"{taken} already exists; pass --overwrite=true to replace it"
    assert isinstance(exc.value, UsageError) and isinstance(exc.value, FileExistsError)
    refuse_existing(taken, overwrite=True)
    assert taken.read_text() == "old"  # the helper only checks; the writer replaces

    with pytest.raises(ExistingOutputError) as exc:
        refuse_existing(taken, label="Output root ", alternative="choose another --root")
    assert str(exc.value) == (
        f"Output root {taken} already exists; pass --overwrite=true to replace it or choose another --root"
    )


def test_an_empty_folder_is_free_only_when_asked(tmp_path):
    folder = tmp_path / "run"
    folder.mkdir()
    with pytest.raises(ExistingOutputError, match="already exists"):
        refuse_existing(folder)
    options = dict(flag="--resume=true", to="continue that run", alternative="choose a new folder")
    refuse_existing(folder, empty_dir_ok=True, **options)
    (folder / "metrics.csv").write_text("")
    with pytest.raises(ExistingOutputError) as exc:
        refuse_existing(folder, empty_dir_ok=True, label="--output_dir=", **options)
    assert str(exc.value) == (
        f"--output_dir={folder} exists and is not empty; pass --resume=true to continue that run or "
        "choose a new folder"
    )


def test_each_writer_refuses_with_the_path_and_the_flag(tmp_path):
    root = tmp_path / "dataset"
    root.mkdir()
    (root / "keep.txt").write_text("mine")
    with pytest.raises(ExistingOutputError) as exc:
        DatasetOutputConfig(root=root).refuse_existing_root()
    assert str(exc.value) == (
        f"Output root {root} already exists; pass --overwrite=true to replace it or choose another --root"
    )
    assert DatasetOutputConfig(root=root, overwrite=True).refuse_existing_root() == root

    frames = {"action": np.zeros((2, 1), dtype=np.float32)}
    features = {"action": {"dtype": "float32", "shape": (1,), "names": None}}
    with pytest.raises(ExistingOutputError) as exc:
        write_dataset([Episode(frames, "t")], repo_id="t/x", root=root, fps=10, features=features)
    assert str(exc.value) == f"Output root {root} already exists; pass --overwrite=true to replace it"

    store = tmp_path / "door.zarr"
    store.mkdir()
    arrays = {"state": np.zeros((2, 3), dtype=np.float32)}
    with pytest.raises(ExistingOutputError) as exc:
        write_dp3_zarr(store, arrays, np.array([2]))
    assert str(exc.value) == f"{store} already exists; pass --overwrite=true to replace it"
    assert sorted(p.name for p in root.iterdir()) == ["keep.txt"] and not any(store.iterdir())
