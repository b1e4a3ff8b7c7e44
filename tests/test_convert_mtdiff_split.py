"""The MTDiff release's sub-optimal split (`<task>-v2/<i>.npz`, the first half of each task's episodes) in
one command: `--select=first_episodes:N`, on a fixture in that layout."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from replay_data import write_mtdiff

from lerobot_sodp.data.sources.select import parse_selection
from lerobot_sodp.scripts import convert as convert_script


def test_first_episodes_per_task_of_an_mtdiff_release(tmp_path, monkeypatch):
    # 12 episodes for reach (numeric order 0..11 differs from the lexicographic one), 3 for push: the first 6
    # of each are kept, all 3 of push
    reach = [12, 30, 9, 15, 5, 6, 7, 8, 9, 10, 21, 13]
    src = write_mtdiff(tmp_path / "mtdiff", {"reach-v2": reach, "push-v2": [40, 11, 20]})
    root = tmp_path / "ds"
    argv = ["lerobot-sodp-convert", "--progress=false", "--format=mtdiff", f"--input={tmp_path / 'mtdiff'}"]
    argv += ["--select=first_episodes:6", "--repo_id=local/mtdiff_sub", f"--root={root}"]
    monkeypatch.setattr(sys, "argv", argv)
    convert_script.main()
    ds = LeRobotDataset("local/mtdiff_sub", root=root)
    lengths = [ds.meta.episodes[i]["length"] for i in range(ds.num_episodes)]
    assert lengths == [40, 11, 20, *reach[:6]]  # tasks in folder order, episodes in numeric order
    last = ds.meta.episodes[ds.num_episodes - 1]
    got = np.stack([ds[i]["observation.state"].numpy() for i in range(last["dataset_from_index"], len(ds))])
    np.testing.assert_array_equal(got, src["reach-v2"][5]["observations"])
    prov = json.loads((root / "meta/provenance.json").read_text())
    assert prov["selection"] == "first_episodes:6"
    assert prov["tasks"]["reach-v2"]["episodes"] == 6 and prov["tasks"]["reach-v2"]["source_episodes"] == 12


@pytest.mark.parametrize("spec", ["first_episodes:0", "first_episodes:x", "first_episodes:1.5"])
def test_bad_episode_count_is_refused(spec):
    with pytest.raises(ValueError, match="first_episodes:N"):
        parse_selection(spec)
