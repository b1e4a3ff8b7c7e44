"""What the reach diagnosis scripts share: a DiffusionPolicy checkpoint at 5 DDIM steps, its processors, and
a split-state reach-v3 env whose episodes go on after a success. Not package code."""

from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
from lerobot.policies.factory import make_pre_post_processors

from lerobot_sodp.envs.metaworld_config import MetaworldStateEnvConfig


def load(path: str):
    """(policy, preprocessor, postprocessor, env) of the checkpoint at `path`."""
    policy = DiffusionPolicy.from_pretrained(path)
    policy.config.num_inference_steps = 5
    policy.diffusion.num_inference_steps = 5
    pre, post = make_pre_post_processors(policy.config, pretrained_path=path)
    cfg = MetaworldStateEnvConfig(task="reach-v3", split_state=True)
    return policy, pre, post, cfg.make_single_env("reach-v3", terminate_on_success=False)
