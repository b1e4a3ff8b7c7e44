"""`--behavior=policy`: any LeRobot checkpoint acting in our envs, with its own pre/post-processors.

Observations go through the same path as in lerobot-eval (`lerobot_sodp.policy_inputs.ObservationAdapter`:
`preprocess_observation`, then the policy's preprocessor), so a checkpoint that lerobot-eval can run can
record data here.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from lerobot_sodp.policy_inputs import ObservationAdapter


class PolicyAct:
    """Action function for `collectors.rollout`; `reset()` clears the policy's queues between episodes."""

    def __init__(self, policy, preprocessor, postprocessor, task: str):
        self.policy, self.post, self.task = policy, postprocessor, task
        self.adapter = ObservationAdapter(preprocessor)

    def reset(self) -> None:
        self.policy.reset()

    def __call__(self, env: gym.Env, obs: dict) -> np.ndarray:
        import torch

        batch = self.adapter(
            {k: np.asarray(v)[None] for k, v in obs.items() if k != "pixels"},
            task=[getattr(env, "task_description", self.task)],
        )
        with torch.inference_mode():
            action = self.policy.select_action(batch)
        action = self.post(action)
        return action[0].to("cpu").numpy()


def policy_behavior(policy_cfg, env_cfg, device: str = "cpu"):
    """Factory (task, seed) -> PolicyAct for a checkpoint config loaded from `--policy.path`."""
    import torch
    from lerobot.policies import make_policy, make_pre_post_processors

    policy_cfg.device = device
    policy = make_policy(cfg=policy_cfg, env_cfg=env_cfg)
    policy.eval()
    preprocessor, postprocessor = make_pre_post_processors(
        policy_cfg=policy_cfg,
        pretrained_path=policy_cfg.pretrained_path,
        preprocessor_overrides={"device_processor": {"device": device}},
    )

    def factory(task: str, seed: int) -> PolicyAct:
        torch.manual_seed(seed)
        return PolicyAct(policy, preprocessor, postprocessor, task)

    return factory
