"""Entry point for LeRobot's plugin discovery, which imports each `lerobot_policy_*` distribution by name."""

import lerobot_sodp  # noqa: F401  (registers the SODP policy, processor steps and env configs)
