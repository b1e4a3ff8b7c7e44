"""`lerobot-sodp-collect --env.type=adroit --behavior=sac` records point clouds beside the flat SAC buffer."""

from __future__ import annotations

import numpy as np
import zarr
from helpers import run_cli


def test_adroit_sac_cli_writes_a_dp3_zarr(tmp_path):
    res = run_cli(
        [
            "lerobot-sodp-collect",
            "--env.type=adroit",
            "--env.task=pen",
            "--env.episode_length=10",
            "--env.n_points=32",
            "--behavior=sac",
            "--sac.steps=41",
            "--sac.learning_starts=20",
            "--sac.batch_size=16",
            f"--output_dir={tmp_path / 'sac'}",
            "--progress=false",
        ]
    )
    assert res.returncode == 0, res.stderr[-3000:]
    group = zarr.open_group(str(tmp_path / "sac" / "pen.zarr"), mode="r")
    np.testing.assert_array_equal(group["meta/episode_ends"][:], [10, 20, 30, 40])
    assert group["data/point_cloud"].shape == (40, 32, 3)
    assert (tmp_path / "sac" / "pen.npz").exists() and (tmp_path / "sac" / "pen_sac.zip").exists()
