"""The fine-tuner's in-loop evaluation is lerobot-eval's protocol: on the same env seeds and the same initial
noise, LeRobot's own `eval_policy` (on the vector env our env configs give lerobot-eval) scores every
episode the same. What remains between the two numbers is which noise is drawn: the in-loop evaluation
fixes it per seed, lerobot-eval draws it fresh."""

import pytest
import torch
from helpers import make_cfg
from lerobot.envs.factory import make_env_pre_post_processors
from lerobot.scripts.lerobot_eval import eval_policy

from eval.eval_noise import in_loop_noise
from lerobot_sodp.envs.vector import make_eval_envs
from lerobot_sodp.finetune.evaluation import eval_seed
from lerobot_sodp.finetune.trainer import evaluate
from lerobot_sodp.scripts.finetune import start_run


def test_in_loop_evaluation_scores_what_lerobot_eval_scores_on_the_same_noise(pretrained, tmp_path):
    # no success ends an episode early: every episode runs its 8 steps in both loops (lerobot-eval's return
    # would otherwise count one step of the next episode)
    cfg = make_cfg(
        pretrained, tmp_path / "run", n_envs=4, n_eval_episodes=8, n_eval_envs=4,
        env_kwargs={"success_distance": 0.0},
    )  # fmt: skip
    run = start_run(cfg)
    try:
        in_loop = evaluate(run)
        policy, n_envs, seed = run.policy, 4, eval_seed(cfg.seed)
        env = make_eval_envs(cfg.env, n_envs, use_async=False)[cfg.env.task_names()[0]][0]
        env_pre, env_post = make_env_pre_post_processors(env_cfg=cfg.env, policy_cfg=policy.config)
        # the in-loop noise: a generator seeded with each round's first episode seed, one draw per chunk
        with in_loop_noise(policy, n_envs, range(seed, seed + 8, n_envs)), torch.no_grad():
            info = eval_policy(
                env, policy, env_pre, env_post, run.preprocessor, run.postprocessor, 8, start_seed=seed
            )
        env.close()
        episodes = info["per_episode"]
        assert [e["seed"] for e in episodes] == list(range(seed, seed + 8))
        assert in_loop["eval_episodes"] == 8
        assert in_loop["eval_success_rate"] == 0.0 == sum(e["success"] for e in episodes)
        # returns are continuous (negative distances): equal means the same actions in every episode
        mean_return = sum(e["sum_reward"] for e in episodes) / 8
        assert in_loop["eval_return"] == pytest.approx(mean_return, rel=1e-5)
        # fresh noise (what lerobot-eval itself draws) gives other episodes
        torch.manual_seed(0)
        env = make_eval_envs(cfg.env, n_envs, use_async=False)[cfg.env.task_names()[0]][0]
        with torch.no_grad():
            fresh = eval_policy(
                env, policy, env_pre, env_post, run.preprocessor, run.postprocessor, 8, start_seed=seed
            )
        env.close()
        assert sum(e["sum_reward"] for e in fresh["per_episode"]) / 8 != pytest.approx(mean_return, rel=1e-3)
    finally:
        run.close()
