"""Env observations -> a policy's normalised input batch, the way lerobot-eval makes it: LeRobot's
`preprocess_observation` (its key mapping), then the checkpoint's own preprocessor.

The one adapter of the fine-tuner (rollouts, evaluation, filming) and of `--behavior=policy` data
collection, so that both feed a policy exactly what lerobot-eval feeds it.
"""

from __future__ import annotations

import numpy as np
from lerobot.envs.utils import preprocess_observation
from torch import Tensor


class ObservationAdapter:
    """Batched env observations (B, ...) -> the preprocessed batch. `keys`: the policy inputs to keep
    (their absence is an error naming what the env gave); None keeps the whole batch."""

    def __init__(self, preprocessor, keys: list[str] | None = None):
        self.preprocessor, self.keys = preprocessor, keys

    def __call__(self, obs: dict[str, np.ndarray], task: list[str] | None = None) -> dict[str, Tensor]:
        """`task`: each row's task description, for policies that read one (LeRobot's `task` key)."""
        batch = preprocess_observation(obs)
        if task is not None:
            batch["task"] = task
        if self.keys is None:
            return self.preprocessor(batch)
        missing = [k for k in self.keys if k not in batch]
        if missing:
            raise KeyError(
                f"env observations {sorted(obs)} map to {sorted(batch)}; the policy needs {missing}"
            )
        out = self.preprocessor({k: batch[k] for k in self.keys})
        return {k: out[k] for k in self.keys}
