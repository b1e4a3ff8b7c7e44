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
    """Action function for `collectors.rollout`; `reset()` clears the policy's queues between episodes.

    A policy samples its noise from torch's global generator (LeRobot's `select_action` takes none of its
    own), so each PolicyAct keeps that generator's state for itself, seeded by `seed`, and swaps it in only
    around its own calls: the draws are those of a global seed at the task's start, and the process's own
    generator is left as it was."""

    def __init__(self, policy, preprocessor, postprocessor, task: str, seed: int, device: str = "cpu"):
        import torch

        self.policy, self.post, self.task = policy, postprocessor, task
        self.adapter = ObservationAdapter(preprocessor)
        dev = torch.device(device)
        self.cuda_devices = [dev.index or 0] if dev.type == "cuda" else []
        with torch.random.fork_rng(devices=self.cuda_devices):
            torch.manual_seed(seed)
            self.rng_state = self._rng_state()

    def _rng_state(self) -> tuple:
        import torch

        return torch.get_rng_state(), [torch.cuda.get_rng_state(d) for d in self.cuda_devices]

    def _set_rng_state(self, state: tuple) -> None:
        import torch

        torch.set_rng_state(state[0])
        for d, cuda_state in zip(self.cuda_devices, state[1], strict=True):
            torch.cuda.set_rng_state(cuda_state, d)

    def reset(self) -> None:
        self.policy.reset()

    def __call__(self, env: gym.Env, obs: dict) -> np.ndarray:
        import torch

        batch = self.adapter(
            {k: np.asarray(v)[None] for k, v in obs.items() if k != "pixels"},
            task=[getattr(env, "task_description", self.task)],
        )
        with torch.random.fork_rng(devices=self.cuda_devices), torch.inference_mode():
            self._set_rng_state(self.rng_state)
            action = self.policy.select_action(batch)
            self.rng_state = self._rng_state()
        action = self.post(action)
        return action[0].to("cpu").numpy()


def policy_behavior(policy_cfg, env_cfg, device: str = "cpu"):
    """Factory (task, seed) -> PolicyAct for a checkpoint config loaded from `--policy.path`."""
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
        return PolicyAct(policy, preprocessor, postprocessor, task, seed, device)

    return factory
