"""`--format=sb3`: a stable-baselines3 replay-buffer pickle (`model.save_replay_buffer(path)`).

Unpickling a file can run arbitrary code, so it is refused unless `--trust_pickle=true`, and even then the
file goes through `BufferUnpickler`: numpy arrays load as numpy makes them, the SB3 buffer, gymnasium
spaces, torch devices and numpy generators load as inert stand-ins (their code never runs, and SB3/torch need
not be importable), and any other global (`os.system`, ...) is refused.

The buffer is read in insertion order (oldest first when it has wrapped around); with several envs each
env's stream is split into episodes separately and episodes are ordered by their start. A wrapped buffer's
oldest episode lost its start; if only its last transition is left it is dropped (an episode needs >= 2
frames). Episodes end where SB3's `dones` is 1 (SB3 stores done = terminated or truncated; `timeouts` marks
the truncations). SB3 does not store `infos`, so there is no `next.success` feature. The task name is
`--task` or the file name.
"""

from __future__ import annotations

import logging
import pickle
from pathlib import Path

import numpy as np

from lerobot_sodp.constants import ACTION, METAWORLD_FPS, NEXT_DONE, NEXT_REWARD, OBS_STATE
from lerobot_sodp.data.sources.flat_npz import episode_ends
from lerobot_sodp.data.sources.formats import Source, SourceTask, replay_features
from lerobot_sodp.data.sources.validate import SourceError, check_array, check_flags

logger = logging.getLogger(__name__)

ARRAYS = ("observations", "actions", "rewards", "dones")

# Globals numpy's own pickles name (numpy 1.x spells `numpy._core` as `numpy.core`), plus the builtins
# protocol 2 uses for bytes and a Dict space's OrderedDict; they are loaded for real.
NUMPY_GLOBALS = {
    ("numpy", "dtype"),
    ("numpy", "ndarray"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy._core.numeric", "_frombuffer"),
    ("_codecs", "encode"),
    ("collections", "OrderedDict"),
}
# Modules whose classes a buffer pickle names but whose data the reader never needs: stand-ins.
INERT_MODULES = ("stable_baselines3.", "gymnasium.spaces.", "gym.spaces.", "numpy.random.")
INERT_GLOBALS = {("torch", "device")}


class Inert:
    """Stands in for an SB3/gymnasium/torch object: keeps the pickled state as attributes, runs no code."""

    def __init__(self, *args, **kwargs) -> None:
        self.args = args

    def __setstate__(self, state) -> None:
        parts = state if isinstance(state, tuple) and len(state) == 2 else (state,)
        for part in parts:
            if isinstance(part, dict):
                self.__dict__.update({str(k): v for k, v in part.items()})
            elif part is not None:
                self.state = part


class BufferUnpickler(pickle.Unpickler):
    """Loads only numpy arrays and inert stand-ins; any other global is refused with a SourceError."""

    def __init__(self, file, path: Path) -> None:
        super().__init__(file)
        self.path = path
        self.stand_ins: dict[tuple[str, str], type] = {}

    def find_class(self, module: str, name: str):
        real_module = module.replace("numpy.core.", "numpy._core.")
        if (real_module, name) in NUMPY_GLOBALS:
            return super().find_class(real_module, name)
        if module.startswith(INERT_MODULES) or (module, name) in INERT_GLOBALS:
            key = (module, name)
            if key not in self.stand_ins:
                self.stand_ins[key] = type(name, (Inert,), {"__module__": module})
            return self.stand_ins[key]
        raise SourceError(
            f"{self.path}: the pickle names the global '{module}.{name}', which an SB3 replay buffer does "
            "not hold; refused to load it (only numpy arrays and SB3/gymnasium/torch objects are allowed)"
        )


def load_sb3_buffer(path: Path):
    """Unpickle the buffer through `BufferUnpickler`, turning unreadable files into SourceError."""
    try:
        with open(path, "rb") as fh:
            return BufferUnpickler(fh, path).load()
    except SourceError:
        raise
    except Exception as err:  # noqa: BLE001  (a damaged pickle can fail in any opcode, with any error)
        raise SourceError(
            f"{path}: unreadable or truncated SB3 replay-buffer pickle ({type(err).__name__}: {err})"
        ) from err


def _count(buf, path: Path, key: str, low: int, high: int | None = None) -> int:
    """An integer bookkeeping attribute (`pos`, `buffer_size`) in [low, high]."""
    value = getattr(buf, key)
    ok = isinstance(value, int | np.integer) and not isinstance(value, bool | np.bool_)
    if not ok or value < low or (high is not None and value > high):
        bound = f"[{low}, {high}]" if high is not None else f">= {low}"
        raise SourceError(f"{path}: attribute '{key}' expected an integer {bound}, got {value!r}")
    return int(value)


def buffer_order(buf, path: Path) -> np.ndarray:
    """Buffer rows in insertion order, from SB3's `buffer_size`, `pos` and `full`."""
    size = _count(buf, path, "buffer_size", 1)
    pos = _count(buf, path, "pos", 0, size)
    full = buf.full
    if not isinstance(full, bool | np.bool_):
        raise SourceError(f"{path}: attribute 'full' expected a bool, got {full!r}")
    if not full and pos == 0:
        raise SourceError(f"{path}: the replay buffer is empty (pos=0, full=False)")
    return np.r_[pos:size, 0:pos] if full else np.arange(pos)


def buffer_columns(buf, path: Path) -> dict[str, np.ndarray]:
    """The four arrays as (buffer_size, n_envs, ...), checked to agree on both, rows in insertion order."""
    size = _count(buf, path, "buffer_size", 1)
    columns = {}
    for key in ARRAYS:  # shapes first: `buffer_size` is only trusted once the arrays have that many rows
        arr = getattr(buf, key)
        if not isinstance(arr, np.ndarray) or arr.ndim < 2 or arr.shape[0] != size:
            shape = arr.shape if isinstance(arr, np.ndarray) else type(arr).__name__
            raise SourceError(
                f"{path}: key '{key}' expected shape (buffer_size={size}, n_envs, ...), got {shape}"
            )
        columns[key] = arr
    n_envs = columns["observations"].shape[1]
    for key, arr in columns.items():
        if arr.shape[1] != n_envs or n_envs == 0:
            raise SourceError(
                f"{path}: key '{key}' expected shape ({size}, n_envs={n_envs}, ...) like 'observations' "
                f"with n_envs >= 1, got {arr.shape}"
            )
    for key in ("observations", "actions"):
        if 0 in columns[key].shape[2:]:
            raise SourceError(f"{path}: key '{key}' has empty frames, shape {columns[key].shape}")
    order = buffer_order(buf, path)
    return {key: arr[order] for key, arr in columns.items()}


def read_sb3(cfg) -> Source:
    path = Path(cfg.input)
    if not cfg.trust_pickle:
        raise SourceError(
            f"{path}: --format=sb3 unpickles the file, which can run arbitrary code; "
            "pass --trust_pickle=true if you trust its origin"
        )
    if not path.is_file():
        raise SourceError(f"{path}: no such file (--input)")
    buf = load_sb3_buffer(path)
    for key in (*ARRAYS, "pos", "full", "buffer_size"):
        if not hasattr(buf, key):
            raise SourceError(
                f"{path}: missing attribute '{key}' on the unpickled {type(buf).__name__}; expected a "
                f"stable_baselines3 ReplayBuffer with {', '.join((*ARRAYS, 'pos', 'full', 'buffer_size'))}"
            )
    if isinstance(buf.observations, dict):
        raise SourceError(
            f"{path}: key 'observations' is a dict (DictReplayBuffer); expected a flat Box buffer"
        )
    cols = buffer_columns(buf, path)
    obs, act, rew, done = (cols[key] for key in ARRAYS)
    size, n_envs = obs.shape[:2]
    episodes = []  # (start position, env, frames)
    for env in range(n_envs):
        where = f"{path} (env {env})"
        frames = {
            OBS_STATE: check_array(obs[:, env].reshape(size, -1), where, "observations", width=cfg.obs_dim),
            ACTION: check_array(act[:, env].reshape(size, -1), where, "actions", width=cfg.action_dim),
            NEXT_REWARD: check_array(rew[:, env], where, "rewards", ndim=1),
            NEXT_DONE: check_flags(done[:, env], where, "dones"),
        }
        head = int(bool(buf.full) and frames[NEXT_DONE][0])  # the oldest episode, cut to its last step
        if head:
            logger.warning(f"{where}: dropping the oldest transition, all that is left of its episode")
        frames = {k: v[head:] for k, v in frames.items()}
        ends, _ = episode_ends(frames[NEXT_DONE], where)
        starts = np.concatenate(([0], ends[:-1]))
        episodes += [
            (int(a) + head, env, {k: v[a:b] for k, v in frames.items()}) for a, b in zip(starts, ends)
        ]
    if not episodes:
        raise SourceError(f"{path}: no episode of at least 2 transitions in the buffer ({size} rows)")
    episodes.sort(key=lambda e: (e[0], e[1]))
    frames_list = [e[2] for e in episodes]
    name = cfg.task or path.stem
    task = SourceTask(
        name=name,
        lengths=[len(f[ACTION]) for f in frames_list],
        load=frames_list.__getitem__,
        origin=str(path),
    )
    obs_dim = frames_list[0][OBS_STATE].shape[1]
    act_dim = frames_list[0][ACTION].shape[1]
    return Source(
        features=replay_features(obs_dim, act_dim, has_success=False),
        fps=cfg.fps or METAWORLD_FPS,
        tasks=[task],
        provenance={"sb3_buffer_size": int(buf.buffer_size), "sb3_full": bool(buf.full), "n_envs": n_envs},
    )
