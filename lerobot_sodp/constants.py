"""Feature keys and defaults shared by the policy, envs and dataset tools.

LeRobot's own keys come from `lerobot.utils.constants`; LeRobot has no point-cloud key, so ours lives here.
"""

from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE, OBS_STR

OBS_POINTCLOUD = f"{OBS_STR}.pointcloud"
NEXT_REWARD = "next.reward"
NEXT_DONE = "next.done"
NEXT_SUCCESS = "next.success"

METAWORLD_OBS_DIM = 39
# The hand's xyz and the gripper opening lead Meta-World's state; objects, their previous frame and the goal
# follow.
METAWORLD_AGENT_DIM = 4
METAWORLD_ACTION_DIM = 4
METAWORLD_FPS = 80
METAWORLD_MAX_EPISODE_STEPS = 500

__all__ = [
    "ACTION",
    "METAWORLD_AGENT_DIM",
    "METAWORLD_ACTION_DIM",
    "METAWORLD_FPS",
    "METAWORLD_MAX_EPISODE_STEPS",
    "METAWORLD_OBS_DIM",
    "NEXT_DONE",
    "NEXT_REWARD",
    "NEXT_SUCCESS",
    "OBS_ENV_STATE",
    "OBS_POINTCLOUD",
    "OBS_STATE",
]
