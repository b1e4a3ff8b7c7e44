"""`--format=dp3_zarr`: 3D Diffusion Policy (DP3) rollouts stored as one zarr group (v2 or v3 store).

DP3's layout (its `ReplayBuffer`): `data/point_cloud (T, N, 6)` (xyz + rgb; some stores keep xyz only, 3),
`data/state (T, S)`, `data/action (T, A)`, optional `data/img`, `data/depth` (not converted), and
`meta/episode_ends (E,)`, the cumulative end index of each episode (the last one equals T). An optional
`data/reward (T,)` becomes `next.reward` and an optional `data/success (T,)` (0/1) `next.success`, as
`lerobot-sodp-collect --env.type=adroit --behavior=sac` writes them; `next.done` marks the last frame of
each episode.

Point clouds become `observation.pointcloud (N, point_dim)` (`--point_dim=3` keeps xyz, 6 also rgb) and
states `observation.state`. float32 values (DP3's dtype) are copied bit for bit; other numeric dtypes are
cast to float32. All shapes are checked from the array metadata before any frame is read; NaNs and infs are
found when each episode is loaded, which stops the conversion before anything is moved to `--root`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lerobot_sodp.constants import ACTION, NEXT_DONE, NEXT_REWARD, NEXT_SUCCESS, OBS_POINTCLOUD, OBS_STATE
from lerobot_sodp.data.sources.formats import Source, SourceTask
from lerobot_sodp.data.sources.validate import SourceError, check_array, check_flags
from lerobot_sodp.envs.adroit_config import ADROIT_ACTION_DIMS, ADROIT_FPS

REQUIRED = ("data/point_cloud", "data/state", "data/action", "meta/episode_ends")


def open_store(path: Path):
    """The zarr root group (format auto-detected: v2 `.zgroup` or v3 `zarr.json`), or a SourceError."""
    import zarr

    if not path.exists():
        raise SourceError(f"{path}: no such zarr store (--input)")
    try:
        return zarr.open_group(str(path), mode="r")
    except Exception as err:  # zarr raises several types for a folder that is not a group
        raise SourceError(f"{path}: not a readable zarr v2/v3 group ({type(err).__name__}: {err})") from err


def read_dp3_zarr(cfg) -> Source:
    """Read a DP3 zarr store named by `cfg.input` as one source task (`cfg.task`, default the file stem)."""
    path = Path(cfg.input)
    group = open_store(path)
    arrays = {}
    for key in REQUIRED:
        try:
            arrays[key] = group[key]
        except KeyError:
            raise SourceError(
                f"{path}: missing array '{key}'; DP3 stores need {list(REQUIRED)}, this one has "
                f"{sorted(_array_keys(group))}"
            ) from None
    points, state, action = arrays["data/point_cloud"], arrays["data/state"], arrays["data/action"]
    length = points.shape[0] if len(points.shape) else 0
    name = cfg.task or path.name.removesuffix(".zarr")

    if len(points.shape) != 3 or points.shape[2] not in (3, 6):
        raise SourceError(
            f"{path}: array 'data/point_cloud' expected shape (T, N, 3) or (T, N, 6), got {points.shape}"
        )
    if points.shape[2] < cfg.point_dim:
        raise SourceError(
            f"{path}: array 'data/point_cloud' has {points.shape[2]} channels per point but --point_dim="
            f"{cfg.point_dim} was asked; expected shape (T, N, {cfg.point_dim}) or wider, got {points.shape}"
        )
    expected_action = cfg.action_dim or ADROIT_ACTION_DIMS.get(name)
    for key, arr, width in (("data/state", state, cfg.obs_dim), ("data/action", action, expected_action)):
        if len(arr.shape) != 2 or (width is not None and arr.shape[1] != width):
            hint = f" (Adroit {name})" if key == "data/action" and name in ADROIT_ACTION_DIMS else ""
            raise SourceError(
                f"{path}: array '{key}' expected shape (T, {width if width else 'D'}){hint}, got {arr.shape}"
            )
        if arr.shape[0] != length:
            raise SourceError(
                f"{path}: array '{key}' has {arr.shape[0]} frames but 'data/point_cloud' has {length}; "
                "expected one length T for every data array"
            )
    for key, arr in (("data/point_cloud", points), ("data/state", state), ("data/action", action)):
        if arr.dtype.kind not in "biuf":
            raise SourceError(f"{path}: array '{key}' expected a numeric dtype, got {arr.dtype}")
    reward, success = _optional(group, "data/reward"), _optional(group, "data/success")
    for key, arr in (("data/reward", reward), ("data/success", success)):
        if arr is not None and tuple(arr.shape) not in ((length,), (length, 1)):
            raise SourceError(f"{path}: array '{key}' expected shape ({length},), got {arr.shape}")

    ends = check_episode_ends(
        read_rows(arrays["meta/episode_ends"], None, None, path, "meta/episode_ends"), length, path
    )
    starts = np.concatenate(([0], ends[:-1]))
    n_points = points.shape[1]
    features = {
        OBS_POINTCLOUD: {"dtype": "float32", "shape": (n_points, cfg.point_dim), "names": None},
        OBS_STATE: {
            "dtype": "float32",
            "shape": (state.shape[1],),
            "names": [f"s{i}" for i in range(state.shape[1])],
        },
        ACTION: {
            "dtype": "float32",
            "shape": (action.shape[1],),
            "names": [f"a{i}" for i in range(action.shape[1])],
        },
        NEXT_DONE: {"dtype": "bool", "shape": (1,), "names": None},
    }
    if reward is not None:
        features[NEXT_REWARD] = {"dtype": "float32", "shape": (1,), "names": None}
    if success is not None:
        features[NEXT_SUCCESS] = {"dtype": "bool", "shape": (1,), "names": None}

    def load(i: int) -> dict[str, np.ndarray]:
        a, b = int(starts[i]), int(ends[i])
        cloud = read_rows(points, a, b, path, "data/point_cloud")[..., : cfg.point_dim]
        if cloud.dtype.kind == "f" and not np.isfinite(cloud).all():
            bad = tuple(
                int(j) + (a if k == 0 else 0) for k, j in enumerate(np.argwhere(~np.isfinite(cloud))[0])
            )
            raise SourceError(f"{path}: array 'data/point_cloud' has a non-finite value at index {bad}")
        done = np.zeros(b - a, dtype=bool)
        done[-1] = True
        frames = {
            OBS_POINTCLOUD: cloud.astype(np.float32, copy=False),
            OBS_STATE: _rows(state, a, b, path, "data/state"),
            ACTION: _rows(action, a, b, path, "data/action"),
            NEXT_DONE: done,
        }
        if reward is not None:
            frames[NEXT_REWARD] = check_array(
                read_rows(reward, a, b, path, "data/reward").reshape(-1), path, "data/reward", ndim=1
            )
        if success is not None:
            flags = read_rows(success, a, b, path, "data/success").reshape(-1)
            frames[NEXT_SUCCESS] = check_flags(flags, path, "data/success")
        return frames

    provenance = {
        "zarr_format": int(group.metadata.zarr_format),
        "source_point_cloud_shape": list(points.shape),
        "point_dim": cfg.point_dim,
        "converted_keys": [
            *REQUIRED,
            *(k for k, v in (("data/reward", reward), ("data/success", success)) if v is not None),
        ],
    }
    task = SourceTask(name=name, lengths=(ends - starts).tolist(), load=load, origin=str(path))
    return Source(features=features, fps=_fps(cfg), tasks=[task], provenance=provenance)


def check_episode_ends(ends: np.ndarray, length: int, path: Path | str) -> np.ndarray:
    """`meta/episode_ends`: integer, strictly increasing, ending at T, episodes of >= 2 frames."""
    key = "meta/episode_ends"
    if ends.ndim != 1 or len(ends) == 0 or ends.dtype.kind not in "iu":
        raise SourceError(
            f"{path}: array '{key}' expected a non-empty integer array (E,), got {ends.dtype} {ends.shape}"
        )
    if ends[-1] != length:
        raise SourceError(
            f"{path}: array '{key}' ends at {int(ends[-1])} but the data arrays have T={length} frames; "
            "expected the last episode end to equal T"
        )
    sizes = np.diff(np.concatenate(([0], ends)))
    if np.any(sizes < 2):
        i = int(np.argmax(sizes < 2))
        raise SourceError(
            f"{path}: array '{key}' gives episode {i} {int(sizes[i])} frame(s) (end {int(ends[i])}); "
            "expected strictly increasing ends, episodes of at least 2 frames (LeRobot's stats need 2)"
        )
    return ends.astype(np.int64)


def read_rows(arr, a: int | None, b: int | None, path: Path, key: str) -> np.ndarray:
    """Rows a:b of a zarr array; a damaged chunk (truncated, bad codec data) is a SourceError."""
    try:
        return np.asarray(arr[a:b])
    except Exception as err:  # the codecs (blosc, zstd, ...) raise RuntimeError, ValueError, ...
        raise SourceError(
            f"{path}: array '{key}' has an unreadable chunk in rows {a or 0}:{b if b is not None else ''} "
            f"({type(err).__name__}: {err})"
        ) from err


def _rows(arr, a: int, b: int, path: Path, key: str) -> np.ndarray:
    rows = read_rows(arr, a, b, path, key)
    return check_array(rows, path, key, width=arr.shape[1]).astype(np.float32, copy=False)


def _optional(group, key: str):
    try:
        return group[key]
    except KeyError:
        return None


def _array_keys(group, prefix: str = "") -> list[str]:
    """Every array path in the store, for the 'missing array' message."""
    keys = []
    for name, member in group.members():
        path = f"{prefix}{name}"
        keys.extend(_array_keys(member, f"{path}/") if hasattr(member, "members") else [path])
    return keys


def _fps(cfg) -> int:
    """Adroit's control rate (100 Hz) unless --fps is given."""

    return ADROIT_FPS if cfg.fps is None else int(cfg.fps)
