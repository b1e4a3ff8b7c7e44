"""State-based Meta-World v3 env in LeRobot's observation convention.

Observation: {"agent_pos": (39,) float32}, which lerobot-eval maps to `observation.state`; with
`split_state=True`, {"agent_pos": (4,) hand xyz and gripper, "environment_state": (35,) objects and goal}
(`observation.state` and `observation.environment_state`, the inputs a LeRobot DiffusionPolicy needs: it
requires an image or an environment state). Each reset draws
one of the task's 50 Meta-World goal/object configurations (MT1 train tasks) from a generator seeded by
`reset(seed=)`, so a seed fixes the episode.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
from gymnasium import spaces

from lerobot_sodp.constants import (
    METAWORLD_ACTION_DIM,
    METAWORLD_AGENT_DIM,
    METAWORLD_FPS,
    METAWORLD_MAX_EPISODE_STEPS,
    METAWORLD_OBS_DIM,
)
from lerobot_sodp.envs.sim_task import SimTaskEnv

os.environ.setdefault("MUJOCO_GL", "egl")


def observation_dims(split_state: bool) -> dict[str, int]:
    """The env's observation keys and their widths."""
    if not split_state:
        return {"agent_pos": METAWORLD_OBS_DIM}
    return {"agent_pos": METAWORLD_AGENT_DIM, "environment_state": METAWORLD_OBS_DIM - METAWORLD_AGENT_DIM}


class MetaworldStateEnv(SimTaskEnv):
    benchmark = "Meta-World"
    metadata = {"render_modes": ["rgb_array"], "render_fps": METAWORLD_FPS}

    def __init__(
        self,
        task: str,
        episode_length: int = METAWORLD_MAX_EPISODE_STEPS,
        terminate_on_success: bool = True,
        camera_name: str = "corner2",
        render_size: int = 224,
        render_mode: str = "rgb_array",
        render_shadows: bool = False,
        render_frames: bool = True,
        split_state: bool = False,
    ):
        super().__init__(
            task,
            episode_length=episode_length,
            max_episode_steps=METAWORLD_MAX_EPISODE_STEPS,
            terminate_on_success=terminate_on_success,
            render_mode=render_mode,
            action_dim=METAWORLD_ACTION_DIM,
            state_dim=METAWORLD_OBS_DIM,
        )
        self.camera_name = camera_name
        self.render_size = render_size
        self.render_shadows = render_shadows
        self.render_frames = render_frames
        self.split_state = split_state
        self.observation_space = spaces.Dict(
            {
                key: spaces.Box(-np.inf, np.inf, shape=(dim,), dtype=np.float32)
                for key, dim in observation_dims(split_state).items()
            }
        )
        self._tasks: list = []
        self._task_rng = np.random.default_rng()

    def _ensure_env(self) -> None:
        if self._env is not None:
            return
        import metaworld

        benchmark = metaworld.MT1(self.task, seed=0)
        self._tasks = list(benchmark.train_tasks)
        self._env = benchmark.train_classes[self.task](
            render_mode="rgb_array",
            camera_name=self.camera_name,
            width=self.render_size,
            height=self.render_size,
        )
        if not self.render_shadows:
            # Through software GL (Mesa on a CPU) the 4096^2 shadow map and 4x multisampling cost ~150 ms a
            # frame whatever the frame size; without them a frame costs ~20 ms. Frames are for videos only.
            self._env.model.vis.quality.shadowsize = 0
            self._env.model.vis.quality.offsamples = 0

    @property
    def sim(self):
        """The underlying Meta-World env (for scripted policies and tests)."""
        self._ensure_env()
        return self._env

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict[str, Any]]:
        super().reset(seed=seed)
        self._ensure_env()
        if seed is not None:
            self._task_rng = np.random.default_rng(seed)
        task_index = int(self._task_rng.integers(len(self._tasks)))
        self._env.set_task(self._tasks[task_index])
        raw_obs, _ = self._env.reset(seed=seed)
        self._start_episode(raw_obs)
        return self._observation(), {
            "is_success": False,
            "task": self.task,
            "task_index": task_index,
        }

    def _observation(self) -> dict[str, np.ndarray]:
        if not self.split_state:
            return {"agent_pos": self._last_obs.copy()}
        return {
            "agent_pos": self._last_obs[:METAWORLD_AGENT_DIM].copy(),
            "environment_state": self._last_obs[METAWORLD_AGENT_DIM:].copy(),
        }

    def render(self) -> np.ndarray:
        if not self.render_frames:
            return np.zeros((self.render_size, self.render_size, 3), dtype=np.uint8)
        self._ensure_env()
        frame = self._env.render()
        if self.camera_name == "corner2":  # Meta-World's corner2 camera renders upside down
            frame = np.flip(frame, (0, 1))
        return np.ascontiguousarray(frame)

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env = None
