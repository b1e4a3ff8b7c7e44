"""A converted MTDiff folder trains with `lerobot-train --policy.type=sodp`, and the checkpoint records data
with `lerobot-sodp-collect --behavior=policy`."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
from helpers import sodp_train_args
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from replay_data import write_mtdiff

BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}


def run(*args: str) -> None:
    res = subprocess.run(
        [str(BIN / args[0]), *args[1:]], capture_output=True, text=True, timeout=300, env=ENV
    )
    assert res.returncode == 0, res.stderr[-3000:]


def test_converted_dataset_trains_and_policy_collects(tmp_path):
    write_mtdiff(tmp_path / "mtd", {"reach-v2": [40, 40, 40], "push-v2": [40, 40]})
    ds_root = tmp_path / "ds"
    run(
        "lerobot-sodp-convert",
        "--format=mtdiff",
        f"--input={tmp_path / 'mtd'}",
        "--select=first:0.7",
        "--repo_id=local/mtd",
        f"--root={ds_root}",
        "--progress=false",
    )
    out = tmp_path / "train"
    run(*sodp_train_args("local/mtd", ds_root, out, steps=4, batch_size=4))
    ckpt = out / "checkpoints/last/pretrained_model"
    cfg = json.loads((ckpt / "config.json").read_text())
    assert cfg["type"] == "sodp" and cfg["input_features"]["observation.state"]["shape"] == [39]

    rec = tmp_path / "policy_ds"
    run(
        "lerobot-sodp-collect",
        "--behavior=policy",
        f"--policy.path={ckpt}",
        "--env.task=reach-v3",
        "--env.episode_length=12",
        "--n_episodes=2",
        f"--root={rec}",
        "--progress=false",
    )
    ds = LeRobotDataset("x", root=rec)
    assert [ds.meta.episodes[i]["length"] for i in range(ds.num_episodes)] == [12, 12]
    actions = np.stack([ds[i]["action"].numpy() for i in range(len(ds))])
    assert actions.shape == (24, 4) and np.isfinite(actions).all()
    assert json.loads((rec / "meta/provenance.json").read_text())["policy_path"] == str(ckpt)
