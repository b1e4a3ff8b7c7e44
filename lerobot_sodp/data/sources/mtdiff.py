"""`--format=mtdiff`: the MTDiff/HarmoDT release layout, `DIR/<task>/<i>.npz`, one episode per file.

Each file holds `observations (T, obs)`, `actions (T, act)`, `rewards (T,)`, `terminals` or `dones (T,)`
and optionally `success`/`successes (T,)` and `next_observations (T, obs)`. Episodes are read in numeric
order of `i`; tasks are the folder names (as in the source, e.g. `reach-v2`). The layout is Meta-World's, so
widths default to its 39-d state and 4-d action (`--obs_dim` / `--action_dim` override them). Shapes are
checked from the .npy headers of every file up front; values (NaN/inf, 0/1 flags) when an episode is loaded.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lerobot_sodp.constants import (
    ACTION,
    METAWORLD_ACTION_DIM,
    METAWORLD_FPS,
    METAWORLD_OBS_DIM,
    NEXT_DONE,
    NEXT_REWARD,
    NEXT_SUCCESS,
    OBS_STATE,
)
from lerobot_sodp.data.sources.formats import Source, SourceTask, replay_features
from lerobot_sodp.data.sources.npz_header import npz_headers
from lerobot_sodp.data.sources.validate import SourceError, check_array, check_flags, check_lengths, load_npz

DONE_KEYS = ("dones", "terminals")
SUCCESS_KEYS = ("success", "successes")


def episode_files(task_dir: Path) -> list[Path]:
    """`<i>.npz` files of a task folder in numeric order of i."""
    files = [p for p in task_dir.glob("*.npz") if p.stem.isdigit()]
    return sorted(files, key=lambda p: int(p.stem))


def read_mtdiff(cfg) -> Source:
    root = Path(cfg.input)
    if not root.is_dir():
        raise SourceError(
            f"{root}: --format=mtdiff expects a folder DIR/<task>/<i>.npz, and this is not a folder"
        )
    task_dirs = sorted(p for p in root.iterdir() if p.is_dir() and episode_files(p))
    if cfg.tasks:
        wanted = [t.strip() for t in cfg.tasks.split(",") if t.strip()]
        by_name = {p.name: p for p in task_dirs}
        missing = [t for t in wanted if t not in by_name]
        if missing:
            raise SourceError(f"{root}: --tasks names {missing} but the task folders are {sorted(by_name)}")
        task_dirs = [by_name[t] for t in wanted]
    if not task_dirs:
        raise SourceError(f"{root}: no task folder with <i>.npz episode files")

    obs_dim = cfg.obs_dim or METAWORLD_OBS_DIM
    act_dim = cfg.action_dim or METAWORLD_ACTION_DIM
    has_success: bool | None = None
    first_file: Path | None = None
    tasks = []
    for task_dir in task_dirs:
        files = episode_files(task_dir)
        lengths = []
        for path in files:
            headers = npz_headers(path)
            shapes = {k: shape for k, (shape, _) in headers.items()}
            for key in ("observations", "actions", "rewards"):
                if key not in shapes:
                    raise SourceError(f"{path}: missing key '{key}'; the file has keys {sorted(shapes)}")
            if not any(k in shapes for k in DONE_KEYS):
                raise SourceError(
                    f"{path}: missing key 'terminals' or 'dones'; the file has keys {sorted(shapes)}"
                )
            _check_width(shapes, path, "observations", obs_dim)
            _check_width(shapes, path, "actions", act_dim)
            if "next_observations" in shapes:
                _check_width(shapes, path, "next_observations", obs_dim)
            file_has_success = any(k in shapes for k in SUCCESS_KEYS)
            if has_success is None:
                has_success, first_file = file_has_success, path
            elif file_has_success != has_success:
                raise SourceError(
                    f"{path}: {'has' if file_has_success else 'missing'} key 'success'/'successes' but "
                    f"{first_file} {'has' if has_success else 'does not'}; every episode must agree"
                )
            flat_keys = ["rewards", _first(shapes, DONE_KEYS)]
            if file_has_success:
                flat_keys.append(_first(shapes, SUCCESS_KEYS))
            for key in flat_keys:
                shape = shapes[key]
                if not (len(shape) == 1 or (len(shape) == 2 and shape[1] == 1)):
                    raise SourceError(f"{path}: key '{key}' expected shape (T,), got {shape}")
            checked = ["observations", "actions", *flat_keys, *({"next_observations"} & shapes.keys())]
            check_lengths({k: np.empty(shapes[k][0]) for k in checked}, path)
            lengths.append(shapes["actions"][0])
        tasks.append(
            SourceTask(
                name=task_dir.name,
                lengths=lengths,
                load=_loader(files, obs_dim, act_dim, has_success),
                origin=str(task_dir),
            )
        )
    features = replay_features(obs_dim, act_dim, bool(has_success))
    provenance = {"episode_files": sum(len(t.lengths) for t in tasks)}
    return Source(features=features, fps=cfg.fps or METAWORLD_FPS, tasks=tasks, provenance=provenance)


def _first(shapes: dict, keys: tuple[str, ...]) -> str:
    return next(k for k in keys if k in shapes)


def _check_width(shapes: dict, path: Path, key: str, width: int) -> None:
    shape = shapes[key]
    if len(shape) != 2 or shape[1] != width:
        raise SourceError(
            f"{path}: key '{key}' expected shape (T, {width}), got {shape} (mtdiff is "
            "Meta-World's layout, 39-d state and 4-d action by default; --obs_dim / --action_dim set others)"
        )


def _loader(files: list[Path], obs_dim: int, act_dim: int, has_success: bool):
    def load(i: int) -> dict[str, np.ndarray]:
        path = files[i]
        arrays = load_npz(path)
        done_key = _first(arrays, DONE_KEYS)
        frames = {
            OBS_STATE: check_array(arrays["observations"], path, "observations", width=obs_dim),
            ACTION: check_array(arrays["actions"], path, "actions", width=act_dim),
            NEXT_REWARD: check_array(arrays["rewards"], path, "rewards", ndim=1),
            NEXT_DONE: check_flags(arrays[done_key], path, done_key),
        }
        if has_success:
            key = _first(arrays, SUCCESS_KEYS)
            frames[NEXT_SUCCESS] = check_flags(arrays[key], path, key)
        if "next_observations" in arrays:
            check_array(arrays["next_observations"], path, "next_observations", width=obs_dim)
        return frames

    return load
