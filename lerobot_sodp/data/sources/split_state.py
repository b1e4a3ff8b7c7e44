"""A Meta-World state source as a LeRobot DiffusionPolicy reads it: hand and objects as two features.

A DiffusionPolicy needs an image or `observation.environment_state` besides `observation.state`, so
`lerobot-sodp-convert --split_state=true` writes the hand's xyz and gripper (the first
`METAWORLD_AGENT_DIM` columns) as `observation.state` and the rest (objects, their previous frame, the goal)
as `observation.environment_state`: the keys `--env.split_state=true` gives the same policy at run time.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from lerobot_sodp.constants import METAWORLD_AGENT_DIM, METAWORLD_OBS_DIM, OBS_ENV_STATE, OBS_STATE
from lerobot_sodp.data.sources.formats import Source, SourceTask
from lerobot_sodp.data.sources.validate import SourceError


def split_state(source: Source, origin: str) -> Source:
    """`source` with its (N, 39) `observation.state` split into the hand (4) and the environment (35)."""
    feature = source.features.get(OBS_STATE)
    width = tuple(feature["shape"]) if feature is not None else None
    if width != (METAWORLD_OBS_DIM,) or OBS_ENV_STATE in source.features:
        raise SourceError(
            f"{origin}: --split_state=true splits a Meta-World state ('{OBS_STATE}' of shape "
            f"({METAWORLD_OBS_DIM},) and no '{OBS_ENV_STATE}'); got '{OBS_STATE}' of shape {width} and "
            f"features {sorted(source.features)}"
        )
    names = feature["names"] or [f"s{i}" for i in range(METAWORLD_OBS_DIM)]
    features = {k: v for k, v in source.features.items() if k != OBS_STATE}
    features = {
        OBS_STATE: {**feature, "shape": (METAWORLD_AGENT_DIM,), "names": names[:METAWORLD_AGENT_DIM]},
        OBS_ENV_STATE: {
            **feature,
            "shape": (METAWORLD_OBS_DIM - METAWORLD_AGENT_DIM,),
            "names": names[METAWORLD_AGENT_DIM:],
        },
        **features,
    }
    tasks = [replace(task, load=_split_loader(task)) for task in source.tasks]
    provenance = {**source.provenance, "split_state": {OBS_STATE: METAWORLD_AGENT_DIM}}
    return Source(features=features, fps=source.fps, tasks=tasks, provenance=provenance)


def _split_loader(task: SourceTask):
    load = task.load

    def split(i: int) -> dict[str, np.ndarray]:
        frames = dict(load(i))
        state = frames.pop(OBS_STATE)
        return {
            OBS_STATE: state[:, :METAWORLD_AGENT_DIM],
            OBS_ENV_STATE: state[:, METAWORLD_AGENT_DIM:],
            **frames,
        }

    return split
