"""`--format=flat`: one replay buffer per task, `<task>.npz`, transitions in insertion order.

Keys: `observations (N, obs)`, `actions (N, act)`, `rewards (N,)`, `dones (N,)` (1 at every episode end,
truncation included) and optionally `success (N,)`. This is what `lerobot-sodp-collect --behavior=sac`
writes. Transitions after the last done (an episode still running when the buffer was saved) form a last,
shorter episode; a single dangling transition is dropped (LeRobot needs at least 2 frames per episode).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from lerobot_sodp.constants import ACTION, METAWORLD_FPS, NEXT_DONE, NEXT_REWARD, NEXT_SUCCESS, OBS_STATE
from lerobot_sodp.data.sources.formats import Source, SourceTask, replay_features
from lerobot_sodp.data.sources.npz_header import npz_headers
from lerobot_sodp.data.sources.validate import SourceError, check_array, check_flags, check_lengths, load_npz

logger = logging.getLogger(__name__)

REQUIRED = ("observations", "actions", "rewards", "dones")


def buffer_files(cfg) -> list[tuple[str, Path]]:
    """(task name, file) pairs named by `--input` (a file, or a folder of <task>.npz) and `--tasks`."""
    path = Path(cfg.input)
    if path.is_file():
        return [(cfg.task or path.stem, path)]
    if not path.is_dir():
        raise SourceError(f"{path}: no such file or folder (--input)")
    files = {p.stem: p for p in sorted(path.glob("*.npz"))}
    if cfg.tasks:
        wanted = [t.strip() for t in cfg.tasks.split(",") if t.strip()]
        missing = [t for t in wanted if t not in files]
        if missing:
            raise SourceError(f"{path}: --tasks names {missing} but the buffers are {sorted(files)}")
        files = {t: files[t] for t in wanted}
    if not files:
        raise SourceError(f"{path}: no <task>.npz buffer in this folder")
    return list(files.items())


def episode_ends(dones: np.ndarray, path: Path | str) -> tuple[np.ndarray, bool]:
    """Cumulative episode ends from done flags; the flag says whether a trailing partial episode was kept."""
    ends = np.flatnonzero(dones) + 1
    n = len(dones)
    tail = n - (ends[-1] if len(ends) else 0)
    kept_tail = tail >= 2
    if kept_tail:
        ends = np.append(ends, n)
    elif tail == 1:
        logger.warning(f"{path}: dropping 1 transition after the last done (an episode needs >= 2 frames)")
    short = np.flatnonzero(np.diff(np.concatenate(([0], ends))) < 2)
    if len(short):
        i = int(short[0])
        raise SourceError(
            f"{path}: key 'dones' ends episode {i} after 1 transition (at index {int(ends[i]) - 1}); "
            "expected episodes of at least 2 transitions"
        )
    return ends, kept_tail


def read_flat(cfg) -> Source:
    obs_dim, act_dim = cfg.obs_dim, cfg.action_dim
    has_success = None
    tasks, tails = [], {}
    for name, path in buffer_files(cfg):
        shapes = {k: s for k, (s, _) in npz_headers(path).items()}
        for key in REQUIRED:
            if key not in shapes:
                raise SourceError(f"{path}: missing key '{key}'; the file has keys {sorted(shapes)}")
        obs_dim = _width(shapes, path, "observations", obs_dim)
        act_dim = _width(shapes, path, "actions", act_dim)
        file_has_success = "success" in shapes
        if has_success is None:
            has_success = file_has_success
        elif has_success != file_has_success:
            raise SourceError(
                f"{path}: key 'success' present in some buffers but not others; every buffer must agree"
            )
        check_lengths({k: np.empty(shapes[k][0]) for k in [*REQUIRED] + ["success"] * file_has_success}, path)
        dones = check_flags(load_npz(path, ["dones"])["dones"], path, "dones")
        ends, tails[name] = episode_ends(dones, path)
        starts = np.concatenate(([0], ends[:-1]))
        tasks.append(
            SourceTask(
                name=name,
                lengths=(ends - starts).tolist(),
                load=_loader(path, starts, ends, obs_dim, act_dim, bool(has_success)),
                origin=str(path),
            )
        )
    features = replay_features(obs_dim, act_dim, bool(has_success))
    return Source(
        features=features,
        fps=cfg.fps or METAWORLD_FPS,
        tasks=tasks,
        provenance={"partial_last_episode": tails},
    )


def _loader(path: Path, starts: np.ndarray, ends: np.ndarray, obs_dim: int, act_dim: int, has_success: bool):
    """Episode loader that reads and checks the whole buffer once, on first use (one task in memory)."""
    cache: dict[str, np.ndarray] = {}

    def load(i: int) -> dict[str, np.ndarray]:
        if not cache:
            arrays = load_npz(path, [*REQUIRED, "success"])
            cache[OBS_STATE] = check_array(arrays["observations"], path, "observations", width=obs_dim)
            cache[ACTION] = check_array(arrays["actions"], path, "actions", width=act_dim)
            cache[NEXT_REWARD] = check_array(arrays["rewards"], path, "rewards", ndim=1)
            cache[NEXT_DONE] = check_flags(arrays["dones"], path, "dones")
            if has_success:
                cache[NEXT_SUCCESS] = check_flags(arrays["success"], path, "success")
        a, b = int(starts[i]), int(ends[i])
        return {key: arr[a:b] for key, arr in cache.items()}

    return load


def _width(shapes: dict, path: Path, key: str, width: int | None) -> int:
    shape = shapes[key]
    if len(shape) != 2 or (width is not None and shape[1] != width):
        raise SourceError(f"{path}: key '{key}' expected shape (N, {width if width else 'D'}), got {shape}")
    return shape[1]
