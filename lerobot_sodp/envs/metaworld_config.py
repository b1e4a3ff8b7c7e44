"""`--env.type=metaworld_state`: state-based Meta-World (39-d observation, 4-d action) for LeRobot.

LeRobot's built-in `metaworld` env is pixel-only; SODP's Meta-World results are state-based, so we ship our
own. This module stays cheap to import: Meta-World and MuJoCo load only when an env is made.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass, field
from typing import ClassVar

import gymnasium as gym
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig

from lerobot_sodp.cli_errors import UsageError
from lerobot_sodp.constants import (
    ACTION,
    METAWORLD_ACTION_DIM,
    METAWORLD_FPS,
    METAWORLD_MAX_EPISODE_STEPS,
    OBS_ENV_STATE,
    OBS_STATE,
)
from lerobot_sodp.envs.base import FinetuneEnvConfig
from lerobot_sodp.envs.sim_task import check_episode_length

MT10_TASKS: tuple[str, ...] = (
    "reach-v3",
    "push-v3",
    "pick-place-v3",
    "door-open-v3",
    "drawer-open-v3",
    "drawer-close-v3",
    "button-press-topdown-v3",
    "peg-insert-side-v3",
    "window-open-v3",
    "window-close-v3",
)


def mt50_tasks() -> tuple[str, ...]:
    """All 50 Meta-World v3 task names, in Meta-World's own order."""
    from metaworld.env_dict import MT50_V3

    return tuple(MT50_V3.keys())


def resolve_metaworld_tasks(task: str) -> list[str]:
    """Expand `mt10` / `mt50` / a comma list into Meta-World v3 names; `-v2` names map to `-v3`.

    The MTDiff/HarmoDT data names tasks `-v2`; Meta-World 3.x renamed them `-v3` with the same layout.
    """
    spec = task.strip().lower()
    if spec == "mt10":
        return list(MT10_TASKS)
    if spec == "mt50":
        return list(mt50_tasks())
    names = [t.strip() for t in task.split(",") if t.strip()]
    if not names:
        raise UsageError(
            "--env.task is empty: give a Meta-World task name (e.g. reach-v3), 'mt10' or 'mt50'."
        )
    known = mt50_tasks()
    out = []
    for name in names:
        v3 = name[: -len("-v2")] + "-v3" if name.endswith("-v2") else name
        if v3 not in known:
            raise UsageError(unknown_task_message(name, v3, known))
        out.append(v3)
    return out


def unknown_task_message(name: str, v3: str, known: tuple[str, ...]) -> str:
    """One line: the nearest valid name (difflib), or the MT10 names when nothing is close."""
    near = difflib.get_close_matches(v3, (*known, "mt10", "mt50"), n=1, cutoff=0.6)
    usage = "--env.task takes an MT50 task name, a comma list of them, 'mt10' or 'mt50'"
    if near:
        return f"Unknown Meta-World task '{name}'; did you mean '{near[0]}'? ({usage})"
    return f"Unknown Meta-World task '{name}'; {usage} (MT10: {', '.join(MT10_TASKS)})"


@EnvConfig.register_subclass("metaworld_state")
@dataclass
class MetaworldStateEnvConfig(FinetuneEnvConfig):
    # A Meta-World v3 task name (any of MT50), a comma-separated list, or `mt10` / `mt50`. Each task is its
    # own evaluation group in lerobot-eval's report.
    task: str = "reach-v3"
    fps: int = METAWORLD_FPS
    # Meta-World's own limit is 500 steps; shorter episodes are allowed, longer are not.
    episode_length: int = METAWORLD_MAX_EPISODE_STEPS
    # Camera and size of `render()` frames (used for lerobot-eval's videos only; the policy sees state).
    camera_name: str = "corner2"
    render_size: int = 224
    # Shadows and multisampling in render() frames (~8x slower through CPU rendering, Mesa); off by default.
    render_shadows: bool = False
    # False: render() returns a black frame without rendering. lerobot-eval always records 10 episodes' videos
    # (10 renders per step, most of a CPU evaluation's time); runs that only need the success rate skip them.
    render_frames: bool = True
    # Observe `agent_pos` (hand xyz and gripper, 4-d) and `environment_state` (objects and goal, 35-d), which
    # lerobot-eval maps to observation.state and observation.environment_state: the inputs a LeRobot
    # DiffusionPolicy needs. False: `agent_pos` is the whole 39-d state, what SODP planners pre-train on.
    split_state: bool = False
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(
        default_factory=lambda: {ACTION: ACTION, "agent_pos": OBS_STATE, "environment_state": OBS_ENV_STATE}
    )

    worker_modules: ClassVar[tuple[str, ...]] = (
        __name__,
        "lerobot_sodp.envs.metaworld_state",
        "metaworld",
        "mujoco",
    )

    def __post_init__(self) -> None:
        limit = " (Meta-World's limit)"
        check_episode_length(self.episode_length, METAWORLD_MAX_EPISODE_STEPS, "--env.episode_length", limit)
        from lerobot_sodp.envs.metaworld_state import observation_dims

        types = {"agent_pos": FeatureType.STATE, "environment_state": FeatureType.ENV}
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(METAWORLD_ACTION_DIM,)),
            **{
                key: PolicyFeature(type=types[key], shape=(dim,))
                for key, dim in observation_dims(self.split_state).items()
            },
        }

    @property
    def gym_kwargs(self) -> dict:
        return {
            "episode_length": self.episode_length,
            "terminate_on_success": self.terminate_on_success,
            "camera_name": self.camera_name,
            "render_size": self.render_size,
            "render_shadows": self.render_shadows,
            "render_frames": self.render_frames,
            "split_state": self.split_state,
        }

    def task_names(self) -> list[str]:
        return resolve_metaworld_tasks(self.task)

    def make_single_env(
        self, task: str | None = None, *, terminate_on_success: bool | None = None
    ) -> gym.Env:
        """One un-vectorised env for `task` (default: the only task of this config)."""
        from lerobot_sodp.envs.metaworld_state import MetaworldStateEnv

        names = self.task_names()
        if task is None:
            if len(names) != 1:
                raise ValueError(f"make_single_env needs a task: this config names {len(names)} tasks.")
            task = names[0]
        kwargs = self.env_kwargs(terminate_on_success)
        return MetaworldStateEnv(task=task, **kwargs)
