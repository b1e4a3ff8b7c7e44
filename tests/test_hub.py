"""Hub round trip without a network: what push_to_hub would upload is complete, and a Hub id resolves
through huggingface_hub's offline cache to a dataset LeRobotDataset reads."""

import json
import os
import shutil
import subprocess
import sys

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from replay_data import write_flat

from lerobot_sodp.data.writing.hub import required_files, upload_file_list
from lerobot_sodp.scripts.convert import ConvertConfig, convert


def _dataset(tmp_path):
    write_flat(tmp_path / "bufs/reach-v3.npz", [30, 20, 25])
    write_flat(tmp_path / "bufs/push-v3.npz", [15, 15], seed=1)
    return convert(
        ConvertConfig(
            format="flat",
            input=str(tmp_path / "bufs"),
            repo_id="user/sodp_test",
            root=tmp_path / "ds",
            progress=False,
        )
    )


def test_upload_list_is_complete_and_sufficient(tmp_path):
    root = _dataset(tmp_path)
    (root / "images/observation.image/episode-000000").mkdir(parents=True)  # LeRobot's temporary PNG frames
    (root / "images/observation.image/episode-000000/frame-000000.png").write_bytes(b"png")
    (root / ".cache/huggingface").mkdir(parents=True)
    (root / ".cache/huggingface/x.lock").write_text("")
    files = upload_file_list(root)
    assert set(required_files(root)) <= set(files)
    assert {
        "README.md",
        "meta/provenance.json",
        "meta/info.json",
        "meta/stats.json",
        "meta/tasks.parquet",
    } <= set(files)
    assert not any(f.startswith(("images/", ".cache/")) for f in files)
    # Exactly the uploaded files make the same dataset.
    copy = tmp_path / "uploaded"
    for rel in files:
        (copy / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(root / rel, copy / rel)
    a, b = LeRobotDataset("user/sodp_test", root=root), LeRobotDataset("user/sodp_test", root=copy)
    assert a.num_frames == b.num_frames == 105
    for i in (0, 44, 104):
        np.testing.assert_array_equal(a[i]["observation.state"].numpy(), b[i]["observation.state"].numpy())
    card = (root / "README.md").read_text()
    assert "lerobot-sodp-convert" in card and "LeRobot" in card


def test_hub_id_resolves_from_offline_cache(tmp_path):
    root = _dataset(tmp_path)
    # Lay the dataset out as snapshot_download leaves it: a snapshot per commit, refs for the v3.0 tag.
    commit = "0123456789abcdef0123456789abcdef01234567"
    repo_dir = tmp_path / "hf/hub/datasets--user--sodp_test"
    shutil.copytree(root, repo_dir / "snapshots" / commit)
    (repo_dir / "refs").mkdir()
    (repo_dir / "refs/v3.0").write_text(commit)
    (repo_dir / "refs/main").write_text(commit)
    code = (
        "import json; from lerobot_sodp.data.writing.hub import pull_dataset;"
        "from lerobot.datasets.lerobot_dataset import LeRobotDataset;"
        "p = pull_dataset('user/sodp_test'); ds = LeRobotDataset('user/sodp_test', root=p);"
        "print(json.dumps({'path': str(p), 'frames': ds.num_frames, 'tasks': sorted(ds.meta.tasks.index),"
        " 'first': ds[0]['observation.state'].tolist()}))"
    )
    env = {
        **os.environ,
        "HF_HUB_OFFLINE": "1",
        "HF_HOME": str(tmp_path / "hf"),
        "HF_HUB_CACHE": str(tmp_path / "hf/hub"),
        "HF_LEROBOT_HOME": str(tmp_path / "lerobot_home"),
    }
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["path"] == str(repo_dir / "snapshots" / commit)
    assert out["frames"] == 105 and out["tasks"] == ["push-v3", "reach-v3"]
    src = np.load(tmp_path / "bufs/push-v3.npz")["observations"][0]
    np.testing.assert_array_equal(np.float32(out["first"]), src)
