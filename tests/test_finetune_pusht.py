"""A LeRobot DiffusionPolicy fine-tuned on LeRobot's own PushT (`--env.type=pusht`): the run's config stays
LeRobot's, its final evaluation scores the episodes LeRobot's eval_policy scores on LeRobot's env (same seeds,
same initial noise), and stock lerobot-eval runs the checkpoint. A tiny policy, CPU, short episodes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from helpers import run_cli
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import PushtEnv
from lerobot.envs.factory import make_env, make_env_pre_post_processors
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
from lerobot.policies.factory import make_pre_post_processors
from lerobot.scripts.lerobot_eval import eval_policy

from eval.eval_noise import in_loop_noise
from lerobot_sodp.constants import ACTION, NEXT_REWARD, OBS_ENV_STATE, OBS_STATE
from lerobot_sodp.envs.pusht import STATE_OBS_TYPE
from lerobot_sodp.finetune.evaluation import eval_seed
from lerobot_sodp.finetune.metrics import read_metrics
from lerobot_sodp.finetune.paths import FINETUNE_CONFIG

EPISODE, N_ENVS, N_EVAL, FT_SEED = 16, 4, 8, 5
ENV_ARGS = ["--env.type=pusht", f"--env.obs_type={STATE_OBS_TYPE}", f"--env.episode_length={EPISODE}"]


def save_tiny_pusht_checkpoint(folder: Path) -> Path:
    """A DiffusionPolicy for PushT's state mode, saved as lerobot-train saves one (pixel-range stats)."""
    torch.manual_seed(0)
    features = {OBS_STATE: 2, OBS_ENV_STATE: 16}
    config = DiffusionConfig(
        input_features={
            OBS_STATE: PolicyFeature(type=FeatureType.STATE, shape=(2,)),
            OBS_ENV_STATE: PolicyFeature(type=FeatureType.ENV, shape=(16,)),
        },
        output_features={ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(2,))},
        n_obs_steps=2, horizon=8, n_action_steps=4, down_dims=(16, 32), kernel_size=3, n_groups=4,
        diffusion_step_embed_dim=16, num_train_timesteps=20, num_inference_steps=5, device="cpu",
        noise_scheduler_type="DDIM",  # deterministic given the initial noise, so episodes can be compared
        push_to_hub=False,
    )  # fmt: skip
    policy = DiffusionPolicy(config).eval()
    stats = {
        key: {"min": torch.zeros(dim), "max": torch.full((dim,), 512.0)}
        for key, dim in {**features, ACTION: 2}.items()
    }
    pre, post = make_pre_post_processors(policy.config, dataset_stats=stats)
    for part in (policy, pre, post):
        part.save_pretrained(folder)
    return folder


def test_a_diffusion_policy_finetuned_on_pusht_is_scored_as_lerobot_scores_it(tmp_path):
    ckpt = save_tiny_pusht_checkpoint(tmp_path / "pretrained")
    out = tmp_path / "ft"
    res = run_cli([
        "lerobot-sodp-finetune", f"--policy.path={ckpt}", *ENV_ARGS, f"--finetune.n_envs={N_ENVS}",
        "--finetune.async_envs=false", f"--finetune.total_env_steps={2 * N_ENVS * EPISODE}",
        "--finetune.n_init_episodes=4", "--finetune.minibatch_size=16", "--finetune.update_epochs=1",
        "--finetune.critic_warmup_iterations=0", "--finetune.eval_freq=0",
        f"--finetune.n_eval_episodes={N_EVAL}", f"--finetune.final_eval_episodes={N_EVAL}",
        "--finetune.torch_threads=1", "--finetune.lr=1e-3", "--finetune.target_kl=null",
        "--finetune.reg=none", "--policy.device=cpu", f"--seed={FT_SEED}", f"--output_dir={out}",
    ])  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    rows = read_metrics(out / "metrics.csv")
    # PPO updated the policy (reg=none: no seeding phase) before the final evaluation
    assert (
        rows[-1]["phase"] == "train"
        and rows[-1]["loss_ppo"] != ""
        and int(rows[-1]["eval_episodes"]) == N_EVAL
    )
    model = out / "checkpoints" / "last" / "pretrained_model"
    assert json.loads((model / "config.json").read_text())["type"] == "diffusion"
    env_record = json.loads((model / FINETUNE_CONFIG).read_text())["env"]
    assert env_record["type"] == "pusht" and env_record["obs_type"] == STATE_OBS_TYPE

    # LeRobot's eval_policy on LeRobot's own PushT env, fed the fine-tuner's evaluation seeds and noise
    torch.set_num_threads(1)
    tuned = DiffusionPolicy.from_pretrained(model).eval()
    pre, post = make_pre_post_processors(tuned.config, pretrained_path=model)
    env_cfg = PushtEnv(obs_type=STATE_OBS_TYPE, episode_length=EPISODE)
    env = make_env(env_cfg, n_envs=N_ENVS)["pusht"][0]
    env_pre, env_post = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=tuned.config)
    seed = eval_seed(FT_SEED)
    with in_loop_noise(tuned, N_ENVS, range(seed, seed + N_EVAL, N_ENVS)), torch.no_grad():
        info = eval_policy(env, tuned, env_pre, env_post, pre, post, N_EVAL, start_seed=seed,
                           return_episode_data=True)  # fmt: skip
    env.close()
    assert [e["seed"] for e in info["per_episode"]] == list(range(seed, seed + N_EVAL))
    ours = float(rows[-1]["eval_success_rate"])
    assert sum(e["success"] for e in info["per_episode"]) == round(ours * N_EVAL)
    # returns (sums of the coverage reward) are continuous: equal means the same actions in every episode
    frames = info["episodes"]
    returns = [frames[NEXT_REWARD][frames["episode_index"] == i][:-1].sum().item() for i in range(N_EVAL)]
    assert sum(returns) > 0  # the T was touched: a return of 0 everywhere could not tell episodes apart
    assert float(rows[-1]["eval_return"]) == pytest.approx(sum(returns) / N_EVAL, rel=1e-5)

    # stock lerobot-eval (no plugin env involved) runs the checkpoint on --env.type=pusht; synchronous envs:
    # LeRobot's async PushT workers start from a forkserver that never imported gym_pusht (no gym id there)
    res = subprocess.run(
        [sys.executable, "-m", "lerobot.scripts.lerobot_eval", f"--policy.path={model}", *ENV_ARGS,
         "--eval.n_episodes=4", "--eval.batch_size=2", "--eval.use_async_envs=false", "--policy.device=cpu",
         f"--output_dir={tmp_path / 'eval'}"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    overall = json.loads((tmp_path / "eval" / "eval_info.json").read_text())["overall"]
    assert overall["n_episodes"] == 4 and 0.0 <= overall["avg_max_reward"] <= 1.0
