"""`--format=sb3`: a stable-baselines3 replay-buffer pickle (`model.save_replay_buffer(path)`).

Unpickling runs arbitrary code, so it is refused unless `--trust_pickle=true`. The buffer is read in
insertion order (oldest first when it has wrapped around); with several envs each env's stream is split
into episodes separately and episodes are ordered by their start. Episodes end where SB3's `dones` is 1
(SB3 stores done = terminated or truncated; `timeouts` marks the truncations). SB3 does not store
`infos`, so there is no `next.success` feature. The task name is `--task` or the file name.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np

from lerobot_sodp.constants import ACTION, METAWORLD_FPS, NEXT_DONE, NEXT_REWARD, OBS_STATE
from lerobot_sodp.data.sources.flat_npz import episode_ends
from lerobot_sodp.data.sources.formats import Source, SourceTask, replay_features
from lerobot_sodp.data.sources.validate import SourceError, check_array, check_flags


def load_sb3_buffer(path: Path):
    """Unpickle the buffer object, turning unreadable files into SourceError."""
    try:
        with open(path, "rb") as fh:
            return pickle.load(fh)
    except (OSError, EOFError, pickle.UnpicklingError, AttributeError, ImportError, ValueError) as err:
        raise SourceError(
            f"{path}: unreadable or truncated SB3 replay-buffer pickle ({type(err).__name__}: {err})"
        ) from err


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
    for key in ("observations", "actions", "rewards", "dones", "pos", "full"):
        if not hasattr(buf, key):
            raise SourceError(
                f"{path}: missing attribute '{key}'; expected a stable_baselines3 ReplayBuffer, "
                f"got {type(buf).__name__}"
            )
    if isinstance(buf.observations, dict):
        raise SourceError(
            f"{path}: key 'observations' is a dict (DictReplayBuffer); expected a flat Box buffer"
        )
    size = buf.buffer_size if buf.full else buf.pos
    if size == 0:
        raise SourceError(f"{path}: the replay buffer is empty (pos=0, full=False)")
    order = np.r_[buf.pos : buf.buffer_size, 0 : buf.pos] if buf.full else np.arange(buf.pos)

    def column(key: str) -> np.ndarray:
        arr = np.asarray(getattr(buf, key))[order]
        if arr.ndim < 2:
            raise SourceError(
                f"{path}: key '{key}' expected shape (buffer_size, n_envs, ...), got {arr.shape}"
            )
        return arr

    obs, act, rew, done = column("observations"), column("actions"), column("rewards"), column("dones")
    n_envs = obs.shape[1]
    episodes = []  # (start position, env, frames)
    for env in range(n_envs):
        where = f"{path} (env {env})"
        frames = {
            OBS_STATE: check_array(obs[:, env].reshape(size, -1), where, "observations", width=cfg.obs_dim),
            ACTION: check_array(act[:, env].reshape(size, -1), where, "actions", width=cfg.action_dim),
            NEXT_REWARD: check_array(rew[:, env], where, "rewards", ndim=1),
            NEXT_DONE: check_flags(done[:, env], where, "dones"),
        }
        ends, _ = episode_ends(frames[NEXT_DONE], where)
        starts = np.concatenate(([0], ends[:-1]))
        episodes += [(int(a), env, {k: v[a:b] for k, v in frames.items()}) for a, b in zip(starts, ends)]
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
