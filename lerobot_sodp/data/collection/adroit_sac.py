"""SAC on Adroit that acts on the flat state and records the point clouds it saw, in DP3's zarr layout.

SODP pre-trains on the first 30% of an RL agent's experience per Adroit task, observed as point clouds
(docs/method.md §1). SAC learns from `state_vector()` (point clouds would make it far slower), while every
transition's point cloud and hand state are recorded alongside, in insertion order:

    lerobot-sodp-collect --env.type=adroit --env.task=door --behavior=sac --sac.steps=100000 --output_dir=D
    lerobot-sodp-convert --format=dp3_zarr --input=D/door.zarr --task=door --select=first:0.3 --root=...

`D/door.zarr` holds `data/point_cloud (T, N, point_dim)`, `data/state (T, 24)` (agent_pos),
`data/action`, `data/reward`, `data/success`, `data/full_state` (what SAC saw) and `meta/episode_ends`;
`D/door.npz` and `D/door_sac.zip` are the usual flat buffer and SAC model of `sac.train_sac`.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import gymnasium as gym
import numpy as np

from lerobot_sodp.cli_errors import UsageError
from lerobot_sodp.data.collection.sac import train_sac
from lerobot_sodp.data.sources.flat_npz import episode_ends
from lerobot_sodp.data.writing.staging import move_into_place, remove_stale_staging, staging_dir
from lerobot_sodp.outputs import refuse_existing


class PointCloudRecorder(gym.Wrapper):
    """Records the dict observation (`pointcloud`, `agent_pos`) *before* each step, as the flat buffer
    records `state_vector()`, so row t of both describes the same transition."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.clouds: list[np.ndarray] = []
        self.states: list[np.ndarray] = []
        self._obs: dict | None = None

    def state_vector(self) -> np.ndarray:
        return self.env.state_vector()

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._obs = obs
        return obs, info

    def step(self, action):
        self.clouds.append(np.asarray(self._obs["pointcloud"], dtype=np.float32))
        self.states.append(np.asarray(self._obs["agent_pos"], dtype=np.float32))
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._obs = obs
        return obs, reward, terminated, truncated, info


def write_dp3_zarr(
    path: Path, arrays: dict[str, np.ndarray], ends: np.ndarray, overwrite: bool = False
) -> Path:
    """Write `arrays` ({"point_cloud": ..., "state": ...}, all (T, ...)) under `data/` and `ends` as
    `meta/episode_ends`, through a temporary sibling moved into place at the end."""
    import zarr

    path = Path(path)
    refuse_existing(path, overwrite=overwrite)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_staging(path)
    tmp = staging_dir(path)
    try:
        root = zarr.open_group(str(tmp), mode="w")
        data = root.require_group("data")
        for key, value in arrays.items():
            data.create_array(key, data=value, chunks=(min(len(value), 100), *value.shape[1:]))
        root.require_group("meta").create_array("episode_ends", data=np.asarray(ends, dtype=np.int64))
        move_into_place(tmp, path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return path


def train_sac_pointcloud(
    env: gym.Env, task: str, out_dir: Path, *, steps: int, seed: int, overwrite: bool = False, **sac_kwargs
) -> Path:
    """Train SAC on `env`'s flat state (see `sac.train_sac`) and write `<out_dir>/<task>.zarr`."""
    out_dir = Path(out_dir)
    target = out_dir / f"{task}.zarr"
    refuse_existing(target, overwrite=overwrite)
    schedule = sac_kwargs.get("schedule")
    if sac_kwargs.get("resume") or (schedule is not None and schedule.checkpoint_every):
        # the recorded point clouds live in this process only
        raise UsageError("Adroit SAC runs neither checkpoint nor resume; leave --sac.checkpoint_every=0")
    recorder = PointCloudRecorder(env)
    npz_path = train_sac(recorder, task, out_dir, steps=steps, seed=seed, overwrite=overwrite, **sac_kwargs)
    with np.load(npz_path) as flat:
        buffer = {key: flat[key] for key in flat.files}
    ends, _ = episode_ends(buffer["dones"].astype(bool), npz_path)
    n = int(ends[-1])  # a dangling single transition after the last done is dropped, as the flat reader does
    arrays = {
        "point_cloud": np.stack(recorder.clouds[:n]),
        "state": np.stack(recorder.states[:n]),
        "action": buffer["actions"][:n],
        "reward": buffer["rewards"][:n],
        "success": buffer["success"][:n].astype(bool),
        "full_state": buffer["observations"][:n],
    }
    return write_dp3_zarr(target, arrays, ends, overwrite=overwrite)
