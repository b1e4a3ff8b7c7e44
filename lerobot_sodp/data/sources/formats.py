"""Registry of source formats for `lerobot-sodp-convert --format=NAME`.

A reader turns one input (a folder or file named by the convert config) into a `Source`: the LeRobot
features, the fps and, per source task, the episode lengths plus a loader for one episode. Lengths come
first so `--select` can pick episodes before any frame is loaded; loaders are called lazily by the writer.

Reader contract::

    def read_xxx(cfg: ConvertConfig) -> Source

It raises `lerobot_sodp.data.sources.validate.SourceError` (naming file, key, expected vs actual) on bad
input, may use `cfg.input`, `cfg.tasks`, `cfg.task`, `cfg.obs_dim`, `cfg.action_dim`, `cfg.point_dim`,
`cfg.trust_pickle` and `cfg.fps`, and must not write anything.

Entries are "module:function" strings imported on first use, so registering a format costs nothing at
import time: a new format is ONE entry in `READERS` (or `register_reader("name", "pkg.mod:func")`).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from lerobot_sodp.constants import ACTION, NEXT_DONE, NEXT_REWARD, NEXT_SUCCESS, OBS_STATE

READERS: dict[str, str] = {
    "mtdiff": "lerobot_sodp.data.sources.mtdiff:read_mtdiff",
    "flat": "lerobot_sodp.data.sources.flat_npz:read_flat",
    "sb3": "lerobot_sodp.data.sources.sb3_buffer:read_sb3",
    "dp3_zarr": "lerobot_sodp.data.sources.dp3_zarr:read_dp3_zarr",
}


@dataclass
class SourceTask:
    """One source task: its episodes in buffer order, loadable one at a time."""

    name: str  # the LeRobot task string, named as in the source
    lengths: list[int]  # transitions per episode, buffer order
    load: Callable[[int], dict[str, np.ndarray]]  # episode i -> {feature key: (T, *shape) array}
    origin: str = ""  # file or folder the task came from, for provenance and error messages

    @classmethod
    def from_arrays(
        cls, name: str, arrays: dict[str, np.ndarray], ends: np.ndarray, origin: str = ""
    ) -> SourceTask:
        """Split feature arrays (N, ...) of one buffer at cumulative episode ends (E,) into episodes."""
        starts = np.concatenate(([0], ends[:-1])).astype(int)
        bounds = list(zip(starts.tolist(), np.asarray(ends, dtype=int).tolist()))

        def load(i: int) -> dict[str, np.ndarray]:
            a, b = bounds[i]
            return {key: arr[a:b] for key, arr in arrays.items()}

        return cls(name=name, lengths=[b - a for a, b in bounds], load=load, origin=origin)


@dataclass
class Source:
    """What a reader found: features (LeRobot format), fps, tasks, and facts for the provenance record."""

    features: dict[str, dict]
    fps: int
    tasks: list[SourceTask]
    provenance: dict = field(default_factory=dict)


def register_reader(name: str, target: str) -> None:
    """Register `target` ("package.module:function") as the reader for `--format=name`."""
    if ":" not in target:
        raise ValueError(f"Reader target must be 'module:function', got {target!r}")
    READERS[name] = target


def get_reader(name: str) -> Callable:
    """Import and return the reader registered as `name`."""
    if name not in READERS:
        raise ValueError(f"Unknown --format={name!r}; expected one of {sorted(READERS)}")
    module_name, func_name = READERS[name].split(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as err:
        raise ValueError(
            f"--format={name} is registered as {READERS[name]} but {err.name} is not installed"
        ) from err
    return getattr(module, func_name)


def replay_features(obs_dim: int, action_dim: int, has_success: bool) -> dict[str, dict]:
    """LeRobot features of a state-based replay buffer (Meta-World: obs 39, action 4)."""
    features = {
        OBS_STATE: {"dtype": "float32", "shape": (obs_dim,), "names": [f"s{i}" for i in range(obs_dim)]},
        ACTION: {"dtype": "float32", "shape": (action_dim,), "names": [f"a{i}" for i in range(action_dim)]},
        NEXT_REWARD: {"dtype": "float32", "shape": (1,), "names": None},
        NEXT_DONE: {"dtype": "bool", "shape": (1,), "names": None},
    }
    if has_success:
        features[NEXT_SUCCESS] = {"dtype": "bool", "shape": (1,), "names": None}
    return features
