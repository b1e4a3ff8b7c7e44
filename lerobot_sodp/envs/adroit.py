"""Adroit hand (gymnasium-robotics door / hammer / pen) with DP3-style point-cloud observations.

Observation: {"pointcloud": (N, point_dim) float32, "agent_pos": (S,) float32}; lerobot-eval maps them to
`observation.pointcloud` and `observation.state`.

Proprioceptive state (`agent_pos`) is the hand's joint angles read from `qpos`, as DP3 does for Adroit:
- `proprio="hand"` (default): the 24 wrist and finger joints WRJ1..THJ0 (DP3's 24-d `agent_pos`), the same
  layout on all three tasks;
- `proprio="actuated"`: every actuated joint, i.e. the arm joints too (door 4: ARTz, ARRx, ARRy, ARRz; hammer
  2: ARRx, ARRy; pen none), so S equals the action length (28 / 26 / 24): the actions are joint position
  targets of exactly these joints.
Object state (door hinge, hammer, pen pose, targets) is *not* in `agent_pos`: the policy sees it through the
point cloud. `state_vector()` gives the full flat gymnasium-robotics observation (39 / 46 / 45) for
state-based SAC acting.

Every reset draws the task's randomisation (door position, nail board height, pen target) from the
gymnasium-robotics RNG seeded by `reset(seed=)`, and the farthest-point-sampling start from a generator
seeded the same way, so a seed fixes the episode and its point clouds.
"""

from __future__ import annotations

import os
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from lerobot_sodp.envs.adroit_config import (
    ADROIT_ACTION_DIMS,
    ADROIT_ARM_JOINTS,
    ADROIT_CROP_BOXES,
    ADROIT_FPS,
    ADROIT_FULL_OBS_DIMS,
    ADROIT_MAX_EPISODE_STEPS,
    ADROIT_TASKS,
    PROPRIO_CHOICES,
    proprio_dim,
)
from lerobot_sodp.envs.sim_task import SimTaskEnv

os.environ.setdefault("MUJOCO_GL", "egl")


class AdroitPointCloudEnv(SimTaskEnv):
    metadata = {"render_modes": ["rgb_array"], "render_fps": ADROIT_FPS}

    def __init__(
        self,
        task: str,
        episode_length: int = ADROIT_MAX_EPISODE_STEPS,
        terminate_on_success: bool = True,
        camera_name: str = "fixed",
        image_width: int = 84,
        image_height: int = 84,
        n_points: int = 512,
        point_dim: int = 3,
        crop_low: tuple[float, float, float] | None = None,
        crop_high: tuple[float, float, float] | None = None,
        proprio: str = "hand",
        render_camera: str = "vil_camera",
        render_size: int = 224,
        pointcloud: bool = True,
        render_mode: str = "rgb_array",
    ):
        """`pointcloud=False` skips depth rendering (zero clouds): the benchmark's no-render baseline."""
        if task not in ADROIT_TASKS:
            raise ValueError(f"Unknown Adroit task '{task}'; expected one of {sorted(ADROIT_TASKS)}")
        super().__init__(
            task,
            episode_length=episode_length,
            max_episode_steps=ADROIT_MAX_EPISODE_STEPS,
            terminate_on_success=terminate_on_success,
            render_mode=render_mode,
            action_dim=ADROIT_ACTION_DIMS[task],
            state_dim=ADROIT_FULL_OBS_DIMS[task],
        )
        if proprio not in PROPRIO_CHOICES:
            raise ValueError(f"proprio must be one of {PROPRIO_CHOICES}, got '{proprio}'")
        if point_dim not in (3, 6):
            raise ValueError(f"point_dim must be 3 (xyz) or 6 (xyz + rgb), got {point_dim}")
        default_low, default_high = ADROIT_CROP_BOXES[task]
        self.camera_name = camera_name
        self.image_size = (image_height, image_width)
        self.n_points = n_points
        self.point_dim = point_dim
        self.crop_low = tuple(default_low if crop_low is None else crop_low)
        self.crop_high = tuple(default_high if crop_high is None else crop_high)
        self.proprio = proprio
        self.render_camera = render_camera
        self.render_size = render_size
        self.use_pointcloud = pointcloud
        start = ADROIT_ARM_JOINTS[task] if proprio == "hand" else 0
        self._proprio_slice = slice(start, start + proprio_dim(task, proprio))
        self.observation_space = spaces.Dict(
            {
                "pointcloud": spaces.Box(-np.inf, np.inf, shape=(n_points, point_dim), dtype=np.float32),
                "agent_pos": spaces.Box(
                    -np.inf, np.inf, shape=(proprio_dim(task, proprio),), dtype=np.float32
                ),
            }
        )
        self._camera = None
        self._video = None
        self._fps_rng = np.random.default_rng()

    @property
    def benchmark(self) -> str:
        return f"Adroit {self.task}"

    def _ensure_env(self) -> None:
        if self._env is not None:
            return
        import gymnasium_robotics

        from lerobot_sodp.envs.pointcloud import DepthPointCloudCamera

        gym.register_envs(gymnasium_robotics)
        self._env = gym.make(ADROIT_TASKS[self.task]).unwrapped
        if self.use_pointcloud:
            self._camera = DepthPointCloudCamera(
                self._env.model,
                self.camera_name,
                width=self.image_size[1],
                height=self.image_size[0],
                n_points=self.n_points,
                point_dim=self.point_dim,
                crop_low=self.crop_low,
                crop_high=self.crop_high,
            )

    @property
    def sim(self):
        """The underlying gymnasium-robotics env (model, data, sites; for tests and scripted policies)."""
        self._ensure_env()
        return self._env

    @property
    def camera(self):
        """The `DepthPointCloudCamera` that makes the point clouds (None when `pointcloud=False`)."""
        self._ensure_env()
        return self._camera

    def _observation(self) -> dict[str, np.ndarray]:
        data = self._env.data
        if self._camera is not None:
            cloud = self._camera(data, rng=self._fps_rng)
        else:
            cloud = np.zeros((self.n_points, self.point_dim), dtype=np.float32)
        agent_pos = np.asarray(data.qpos[self._proprio_slice], dtype=np.float32)
        return {"pointcloud": cloud, "agent_pos": agent_pos}

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict[str, Any]]:
        super().reset(seed=seed)
        self._ensure_env()
        if seed is not None:
            self._fps_rng = np.random.default_rng(seed)
        raw_obs, _ = self._env.reset(seed=seed, options=options)
        self._start_episode(raw_obs)
        return self._observation(), {"is_success": False, "task": self.task}

    def render(self) -> np.ndarray:
        """(render_size, render_size, 3) uint8 frame from `render_camera` (lerobot-eval's videos)."""
        self._ensure_env()
        if self._video is None:
            import mujoco

            # No shadow map and no multisampling for video frames: through software GL they cost ~10x the
            # frame (64 -> 5 ms). The renderer reads these at creation only, so the model is restored after.
            quality = self._env.model.vis.quality
            saved = (quality.shadowsize, quality.offsamples)
            quality.shadowsize, quality.offsamples = 0, 0
            try:
                self._video = mujoco.Renderer(
                    self._env.model, height=self.render_size, width=self.render_size
                )
            finally:
                quality.shadowsize, quality.offsamples = saved
        self._video.update_scene(self._env.data, camera=self.render_camera)
        return self._video.render().copy()

    def close(self) -> None:
        for renderer in (self._camera, self._video):
            if renderer is not None:
                renderer.close()
        self._camera = None
        self._video = None
        if self._env is not None:
            self._env.close()
            self._env = None
