"""`--behavior=policy` samples a checkpoint's noise from a generator state of its own: the draws are those of
a global seed at the task's start (the data of a seed is what it was), and the process's global generator is
left as it was (collecting changes nothing else in the process)."""

from __future__ import annotations

import numpy as np
import torch
from lerobot.configs.policies import PreTrainedConfig

from lerobot_sodp.data.collection.collectors import rollout
from lerobot_sodp.data.collection.policy_behavior import policy_behavior
from lerobot_sodp.envs.metaworld_config import MetaworldStateEnvConfig


def test_policy_behavior_owns_its_seeded_generator(pretrained):
    cfg = PreTrainedConfig.from_pretrained(pretrained)
    cfg.pretrained_path = str(pretrained)
    env_cfg = MetaworldStateEnvConfig(task="reach-v3", episode_length=6)
    factory = policy_behavior(cfg, env_cfg)
    env = env_cfg.make_single_env("reach-v3")
    try:
        torch.manual_seed(123)
        before = torch.get_rng_state()
        first = rollout(env, factory("reach-v3", 7), seed=0, task="reach-v3").frames["action"]
        assert torch.equal(torch.get_rng_state(), before)  # the global generator is untouched
        # the draws of a global seed of 7 at the task's start, the way the collector once seeded
        act = factory("reach-v3", 7)
        act.reset()
        obs, _ = env.reset(seed=0)
        torch.manual_seed(7)
        batch = act.adapter({k: np.asarray(v)[None] for k, v in obs.items()}, task=["reach-v3"])
        with torch.inference_mode():
            reference = act.post(act.policy.select_action(batch))[0].numpy()
        np.testing.assert_array_equal(first[0], reference)
        # another seed draws other noise; the same seed again, the same episode
        other = rollout(env, factory("reach-v3", 8), seed=0, task="reach-v3").frames["action"]
        again = rollout(env, factory("reach-v3", 7), seed=0, task="reach-v3").frames["action"]
        assert not np.array_equal(first, other)
        np.testing.assert_array_equal(first, again)
    finally:
        env.close()
