"""`--env.type=adroit`: Adroit hand door / hammer / pen with DP3-style point-cloud observations for LeRobot.

SODP's point-cloud results are on these three tasks (docs/method.md §1). This module stays cheap to import:
MuJoCo, gymnasium-robotics and open3d load only when an env is made. The per-task numbers below are read from
the gymnasium-robotics 1.4 scenes (see `datasets/adroit_pointcloud.md`).
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass, field
from typing import ClassVar

import gymnasium as gym
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig

from lerobot_sodp.cli_errors import UsageError
from lerobot_sodp.constants import ACTION, OBS_POINTCLOUD, OBS_STATE
from lerobot_sodp.envs.base import FinetuneEnvConfig
from lerobot_sodp.envs.sim_task import check_episode_length

ADROIT_TASKS: dict[str, str] = {
    "door": "AdroitHandDoor-v1",
    "hammer": "AdroitHandHammer-v1",
    "pen": "AdroitHandPen-v1",
}
ADROIT_ACTION_DIMS: dict[str, int] = {"door": 28, "hammer": 26, "pen": 24}
# Length of the full flat gymnasium-robotics observation (what a state-based SAC agent acts on).
ADROIT_FULL_OBS_DIMS: dict[str, int] = {"door": 39, "hammer": 46, "pen": 45}
# qpos index of the first actuated joint; actuated joints are contiguous from there: door has 4 arm joints
# (ARTz, ARRx, ARRy, ARRz), hammer 2 (ARRx, ARRy), pen none, then the 24 wrist and finger joints WRJ1..THJ0.
ADROIT_ARM_JOINTS: dict[str, int] = {"door": 4, "hammer": 2, "pen": 0}
ADROIT_HAND_JOINTS = 24
# gymnasium-robotics registers all three with max_episode_steps=200; control runs at 1/dt = 100 Hz.
ADROIT_MAX_EPISODE_STEPS = 200
ADROIT_FPS = 100
# Workspace boxes in the world frame (metres): everything above the table top (z = 0) over the table, which
# drops the table surface, the floor and the far background and keeps the hand, forearm and task objects.
ADROIT_CROP_BOXES: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "door": ((-0.5, -0.6, 0.005), (0.5, 0.6, 1.0)),
    "hammer": ((-0.45, -0.6, 0.005), (0.45, 0.45, 1.0)),
    "pen": ((-0.45, -0.6, 0.005), (0.45, 0.45, 1.0)),
}
PROPRIO_CHOICES = ("hand", "actuated")


def proprio_dim(task: str, proprio: str) -> int:
    """Length of `agent_pos`: 24 hand joints (DP3's choice) or every actuated joint (= the action length)."""
    return ADROIT_HAND_JOINTS if proprio == "hand" else ADROIT_ACTION_DIMS[task]


def check_adroit_task(task: str | None) -> str:
    """The task name, or a clear error: one task per config, as the three tasks' action sizes differ."""
    name = (task or "").strip().lower()
    if name not in ADROIT_TASKS:
        near = difflib.get_close_matches(name, sorted(ADROIT_TASKS), n=1, cutoff=0.5)
        hint = f"did you mean '{near[0]}'? " if near else ""
        raise UsageError(
            f"Unknown Adroit task '{task}'; {hint}--env.task takes one of {sorted(ADROIT_TASKS)} "
            "(one task per run: their action sizes differ)."
        )
    return name


@EnvConfig.register_subclass("adroit")
@dataclass
class AdroitEnvConfig(FinetuneEnvConfig):
    # door | hammer | pen (one per config: their action sizes are 28 / 26 / 24).
    task: str = "door"
    fps: int = ADROIT_FPS
    # gymnasium-robotics' own limit is 200 steps; shorter episodes are allowed, longer are not.
    episode_length: int = ADROIT_MAX_EPISODE_STEPS
    # Depth camera of the point cloud (a camera of the scene; `fixed` sees the table top closest), its size.
    camera_name: str = "fixed"
    image_width: int = 84
    image_height: int = 84
    # Points per cloud after farthest-point sampling; 3 = xyz (world frame, metres), 6 = xyz + rgb in [0, 1].
    n_points: int = 512
    point_dim: int = 3
    # Workspace crop box in the world frame (metres); None = the task's default in ADROIT_CROP_BOXES.
    crop_low: list[float] | None = None
    crop_high: list[float] | None = None
    # `hand`: the 24 wrist + finger joint angles (as DP3); `actuated`: also the arm joints (= action length).
    proprio: str = "hand"
    # Camera and size of `render()` frames (lerobot-eval's videos only; the policy sees the point cloud).
    render_camera: str = "vil_camera"
    render_size: int = 224
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(
        default_factory=lambda: {ACTION: ACTION, "agent_pos": OBS_STATE, "pointcloud": OBS_POINTCLOUD}
    )

    worker_modules: ClassVar[tuple[str, ...]] = (
        __name__,
        "lerobot_sodp.envs.adroit",
        "gymnasium_robotics",
        "mujoco",
        "open3d",
    )

    def __post_init__(self) -> None:
        self.task = check_adroit_task(self.task)
        limit = " (gymnasium-robotics' limit)"
        check_episode_length(self.episode_length, ADROIT_MAX_EPISODE_STEPS, "--env.episode_length", limit)
        if self.point_dim not in (3, 6):
            raise ValueError(f"--env.point_dim must be 3 (xyz) or 6 (xyz + rgb); got {self.point_dim}.")
        if self.n_points < 1 or self.image_width < 1 or self.image_height < 1:
            raise ValueError("--env.n_points, --env.image_width and --env.image_height must be >= 1.")
        if self.proprio not in PROPRIO_CHOICES:
            raise ValueError(f"--env.proprio must be one of {PROPRIO_CHOICES}; got '{self.proprio}'.")
        for name in ("crop_low", "crop_high"):
            value = getattr(self, name)
            if value is not None and len(value) != 3:
                raise ValueError(f"--env.{name} must be 3 numbers (x, y, z in metres); got {value}.")
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(ADROIT_ACTION_DIMS[self.task],)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(proprio_dim(self.task, self.proprio),)),
            "pointcloud": PolicyFeature(type=FeatureType.STATE, shape=(self.n_points, self.point_dim)),
        }

    def crop_box(self, task: str) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """(low, high) crop corners for `task`: the config's when given, else the task's measured default."""
        low, high = ADROIT_CROP_BOXES[task]
        return (
            tuple(self.crop_low) if self.crop_low is not None else low,
            tuple(self.crop_high) if self.crop_high is not None else high,
        )

    @property
    def gym_kwargs(self) -> dict:
        return {
            "episode_length": self.episode_length,
            "terminate_on_success": self.terminate_on_success,
            "camera_name": self.camera_name,
            "image_width": self.image_width,
            "image_height": self.image_height,
            "n_points": self.n_points,
            "point_dim": self.point_dim,
            "proprio": self.proprio,
            "render_camera": self.render_camera,
            "render_size": self.render_size,
        }

    def task_names(self) -> list[str]:
        return [self.task]

    def make_single_env(
        self, task: str | None = None, *, terminate_on_success: bool | None = None
    ) -> gym.Env:
        """One un-vectorised env for `task` (default: this config's task)."""
        from lerobot_sodp.envs.adroit import AdroitPointCloudEnv

        task = self.task if task is None else check_adroit_task(task)
        low, high = self.crop_box(task)
        kwargs = self.env_kwargs(terminate_on_success)
        return AdroitPointCloudEnv(task=task, crop_low=low, crop_high=high, **kwargs)
