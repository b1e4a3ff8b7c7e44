"""RL fine-tuning of LeRobot's own DiffusionPolicy: the adapter's chain is the policy's, its log-probs are the
sampler's, and a fine-tuned checkpoint stays a `type: diffusion` checkpoint that LeRobot loads and
lerobot-eval scores as the fine-tuner does. Tiny policies built here, CPU, the toy env."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from helpers import run_cli
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.factory import make_env_pre_post_processors
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
from lerobot.policies.factory import make_pre_post_processors
from lerobot.scripts.lerobot_eval import eval_policy
from lerobot.utils.random_utils import set_seed
from safetensors.torch import load_file

from eval.eval_noise import in_loop_noise
from lerobot_sodp import diffusion
from lerobot_sodp.config_loading import load_policy_config
from lerobot_sodp.constants import ACTION, NEXT_REWARD, OBS_ENV_STATE, OBS_STATE
from lerobot_sodp.envs.vector import make_eval_envs
from lerobot_sodp.finetune.chain import ChainSampler, FineTunedChain
from lerobot_sodp.finetune.checkpoint import check_start
from lerobot_sodp.finetune.evaluation import eval_seed
from lerobot_sodp.finetune.lerobot_diffusion import DiffusionDenoiser
from lerobot_sodp.finetune.metrics import read_metrics
from lerobot_sodp.finetune.objectives import ppo_loss

STATE_DIM, ENV_DIM, ACTION_DIM = 3, 2, 2
N_OBS, HORIZON, N_ACTION, STEPS = 2, 8, 4, 5
FT_SEED, EVAL_CLI_SEED = 11, 3
SCHEDULERS = [("DDIM", "epsilon"), ("DDIM", "sample"), ("DDPM", "epsilon"), ("DDPM", "sample")]


def tiny_config(scheduler: str = "DDIM", prediction: str = "epsilon", **overrides) -> DiffusionConfig:
    return DiffusionConfig(
        input_features={
            OBS_STATE: PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,)),
            OBS_ENV_STATE: PolicyFeature(type=FeatureType.ENV, shape=(ENV_DIM,)),
        },
        output_features={ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))},
        n_obs_steps=N_OBS, horizon=HORIZON, n_action_steps=N_ACTION, down_dims=(16, 32), kernel_size=3,
        n_groups=4, diffusion_step_embed_dim=16, num_train_timesteps=20, num_inference_steps=STEPS,
        noise_scheduler_type=scheduler, prediction_type=prediction, device="cpu", push_to_hub=False,
        **overrides,
    )  # fmt: skip


def tiny_policy(scheduler: str = "DDIM", prediction: str = "epsilon", seed: int = 0) -> DiffusionPolicy:
    torch.manual_seed(seed)
    return DiffusionPolicy(tiny_config(scheduler, prediction)).eval()


def observations(batch: int = 3, seed: int = 1) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        OBS_STATE: torch.randn(batch, N_OBS, STATE_DIM, generator=g),
        OBS_ENV_STATE: torch.randn(batch, N_OBS, ENV_DIM, generator=g),
    }


@pytest.mark.parametrize(("scheduler", "prediction"), SCHEDULERS)
def test_the_adapters_chain_is_predict_action_chunks(scheduler, prediction):
    """Same initial noise: DDIM at eta = 0 and DDPM's own posterior noise (the global RNG, as diffusers'
    DDPMScheduler draws it) give LeRobot's actions, with the clip range active (an untrained UNet's x_0
    predictions fall outside [-1, 1])."""
    policy = tiny_policy(scheduler, prediction)
    denoiser = DiffusionDenoiser(policy.diffusion, STEPS)
    assert denoiser.schedule.posterior == {"DDIM": "ddim", "DDPM": "ddpm"}[scheduler]
    assert torch.equal(denoiser.schedule.alphas_cumprod, policy.diffusion.noise_scheduler.alphas_cumprod)
    obs = observations()
    noise = torch.randn(3, HORIZON, ACTION_DIM, generator=torch.Generator().manual_seed(2))
    torch.manual_seed(3)
    theirs = policy.predict_action_chunk(obs, noise=noise)
    eta = 0.0 if scheduler == "DDIM" else 1.0
    torch.manual_seed(3)
    with torch.no_grad():
        ours = diffusion.sample(
            denoiser.eps, denoiser.encode(obs), denoiser.schedule, denoiser.chunk_shape, STEPS, eta=eta,
            noise=noise,
        ).actions  # fmt: skip
    executed = slice(N_OBS - 1, N_OBS - 1 + N_ACTION)
    assert theirs.shape == (3, N_ACTION, ACTION_DIM)
    torch.testing.assert_close(ours[:, executed], theirs, atol=1e-5, rtol=0)
    # the DDPM chain is random: another draw of its per-step noise gives other actions
    if scheduler == "DDPM":
        torch.manual_seed(4)
        other = policy.predict_action_chunk(obs, noise=noise)
        assert (other - theirs).abs().max() > 1e-3


@pytest.mark.parametrize(("scheduler", "prediction"), SCHEDULERS)
@pytest.mark.parametrize("ft_denoising_steps", [None, 2])
def test_recomputed_log_probs_are_the_sampling_log_probs(scheduler, prediction, ft_denoising_steps):
    """PPO's ratio is 1 before the first update: `log_probs` and `pair_log_probs` of the sampled chains give
    the log-probs the sampler recorded, through the whole chain or its last K' steps (the frozen copy runs
    the others), with DPPO's guards on. The log-probs are float32 sums over the chunk's executed dims: the
    recomputation, in batches of other shapes, differs from the sampler's by round-off that depends on the
    CPU's kernels (relative ~2e-6 on an AVX-512 EPYC), so they are compared to float32 precision, and the
    ratio PPO forms from them (the per-dim mean, its default) to 1e-5."""
    policy = tiny_policy(scheduler, prediction)
    executed = slice(N_OBS - 1, N_OBS - 1 + N_ACTION)
    mask = torch.zeros(HORIZON, 1)
    mask[executed] = 1.0
    chain = FineTunedChain(
        DiffusionDenoiser(policy.diffusion, STEPS), ft_denoising_steps, log_prob_mask=mask, noise_clip=3.0,
        log_prob_clamp=(-5.0, None), sampler=ChainSampler(STEPS, 1.0, 0.1, executed),
    )  # fmt: skip
    obs = observations(batch=4)
    torch.manual_seed(5)
    chains, old = chain.sample(obs)
    n_ft = STEPS if ft_denoising_steps is None else ft_denoising_steps
    assert chains.shape == (4, STEPS + 1, HORIZON, ACTION_DIM) and old.shape == (4, n_ft)
    assert torch.isfinite(old).all()
    assert chain.log_prob_dims == N_ACTION * ACTION_DIM
    with torch.no_grad():
        whole = chain.log_probs(obs, chains)
        # every (chunk, step) pair in one call
        b, k = torch.meshgrid(torch.arange(4), torch.arange(n_ft), indexing="ij")
        b, k = b.flatten(), k.flatten()
        steps = torch.tensor(chain.ft_indices)[k]
        pair_obs = {key: v[b] for key, v in obs.items()}
        pairs = chain.pair_log_probs(pair_obs, chains[b, steps], chains[b, steps + 1], k).view(4, n_ft)
    for recomputed in (whole, pairs):
        torch.testing.assert_close(recomputed, old, atol=1e-5, rtol=1e-5)
        ratio = torch.exp((recomputed - old) / chain.log_prob_dims)
        assert (ratio - 1.0).abs().max() < 1e-5


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_ppo_through_the_adapters_chain_moves_the_executed_actions_the_rewards_way(sign):
    """The PPO gradient points the right way through the policy's own UNet: with the reward `sign` times the
    mean of the executed actions' first dimension, a few PPO iterations move that mean the reward's way in
    the stochastic chain and in LeRobot's deterministic predict_action_chunk alike."""
    policy = tiny_policy()
    executed = slice(N_OBS - 1, N_OBS - 1 + N_ACTION)
    mask = torch.zeros(HORIZON, 1)
    mask[executed] = 1.0
    denoiser = DiffusionDenoiser(policy.diffusion, STEPS)
    chain = FineTunedChain(
        denoiser, None, log_prob_mask=mask, noise_clip=3.0, log_prob_clamp=(-5.0, None),
        sampler=ChainSampler(STEPS, 1.0, 0.1, executed),
    )  # fmt: skip
    obs = {k: v.repeat(16, 1, 1) for k, v in observations(batch=4).items()}
    noise = torch.randn(64, HORIZON, ACTION_DIM, generator=torch.Generator().manual_seed(6))
    optimizer = torch.optim.Adam(denoiser.parameters(), lr=1e-3, eps=1e-5)
    torch.manual_seed(7)

    def deterministic() -> float:
        with torch.no_grad():
            return policy.predict_action_chunk(obs, noise=noise)[..., 0].mean().item()

    start, stochastic = deterministic(), []
    for _ in range(4):
        chains, old = chain.sample(obs)
        reward = sign * chains[:, -1, executed, 0].mean(dim=1)
        stochastic.append(reward.mean().item())
        advantages = (reward - reward.mean()) / (reward.std() + 1e-8)
        b, k = torch.meshgrid(torch.arange(64), torch.arange(STEPS), indexing="ij")
        b, k = b.flatten(), k.flatten()
        for _epoch in range(3):
            new = chain.pair_log_probs(
                {key: v[b] for key, v in obs.items()}, chains[b, k], chains[b, k + 1], k
            )
            loss, _ = ppo_loss(new, old[b, k], advantages[b], 0.2, log_prob_scale=1.0 / chain.log_prob_dims)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    assert sign * (deterministic() - start) > 0.1
    assert stochastic[-1] > stochastic[0] + 0.1


def test_the_adapter_trains_the_policys_own_weights_with_its_own_loss():
    """The denoiser's parameters are the policy's (no copy); its BC loss is LeRobot's compute_loss."""
    policy = tiny_policy()
    denoiser = DiffusionDenoiser(policy.diffusion, STEPS)
    assert {id(p) for p in denoiser.parameters()} == {id(p) for p in policy.diffusion.parameters()}
    obs = observations(batch=6)
    chunks = torch.rand(6, HORIZON, ACTION_DIM) * 2 - 1
    torch.manual_seed(9)
    ours = denoiser.loss(obs, chunks)
    torch.manual_seed(9)
    pad = torch.zeros(6, HORIZON, dtype=torch.bool)
    theirs, _ = policy.forward({**obs, ACTION: chunks, "action_is_pad": pad})
    torch.testing.assert_close(ours, theirs)
    ours.backward()
    assert policy.diffusion.unet.final_conv[-1].weight.grad.abs().sum() > 0


def test_a_scheduler_setting_the_chain_does_not_take_is_refused():
    policy = tiny_policy()
    policy.diffusion.noise_scheduler.register_to_config(timestep_spacing="trailing")
    with pytest.raises(
        ValueError, match=r"set_timesteps\(5\) gives timesteps \[19, 15, 11, 7, 3\].*timestep_spacing"
    ):
        DiffusionDenoiser(policy.diffusion, STEPS)


# ---- The fine-tuner end to end on a tiny DiffusionPolicy (the toy env, with an environment state)

TOY = ["--env.type=sodp_toy_target", "--env.video_episodes=0", f"--env.obs_dim={STATE_DIM}",
       f"--env.env_state_dim={ENV_DIM}", f"--env.action_dim={ACTION_DIM}", "--env.episode_length=8",
       "--env.success_distance=0.6"]  # fmt: skip


def save_tiny_checkpoint(folder: Path) -> Path:
    """A DiffusionPolicy checkpoint as lerobot-train writes one: config, weights, processors with stats."""
    policy = tiny_policy()
    stats = {
        OBS_STATE: {"min": -torch.ones(STATE_DIM) * 3, "max": torch.ones(STATE_DIM) * 3},
        OBS_ENV_STATE: {"min": -torch.ones(ENV_DIM) * 3, "max": torch.ones(ENV_DIM) * 3},
        ACTION: {"min": -torch.ones(ACTION_DIM), "max": torch.ones(ACTION_DIM)},
    }
    pre, post = make_pre_post_processors(policy.config, dataset_stats=stats)
    for part in (policy, pre, post):
        part.save_pretrained(folder)
    return folder


def finetune_args(ckpt: Path, out: Path, total: int, *extra: str) -> list[str]:
    return [
        "lerobot-sodp-finetune", f"--policy.path={ckpt}", *TOY, "--finetune.n_envs=4",
        "--finetune.async_envs=false", f"--finetune.total_env_steps={total}", "--finetune.n_init_episodes=4",
        "--finetune.minibatch_size=16", "--finetune.update_epochs=2", "--finetune.critic_warmup_iterations=0",
        "--finetune.eval_freq=0", "--finetune.n_eval_episodes=4", "--finetune.final_eval_episodes=20",
        "--finetune.save_freq=1", "--finetune.torch_threads=1", "--finetune.lr=1e-3",
        "--finetune.target_kl=null", "--policy.device=cpu", f"--output_dir={out}", *extra,
    ]  # fmt: skip


def lerobot_eval(ckpt: Path, out: Path, n_episodes: int) -> dict:
    """LeRobot's own lerobot-eval main, in a process that registers the toy env first."""
    code = (
        "import sys, lerobot_sodp.envs.toy_target; from lerobot.scripts.lerobot_eval import main; "
        "sys.argv[0] = 'lerobot-eval'; main()"
    )
    args = [f"--policy.path={ckpt}", *TOY, f"--eval.n_episodes={n_episodes}", "--eval.batch_size=4",
            "--eval.use_async_envs=false",
            "--policy.device=cpu", f"--seed={EVAL_CLI_SEED}", f"--output_dir={out}"]  # fmt: skip
    # one torch thread, as the in-process loops it is compared with
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    res = subprocess.run(
        [sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=600, env=env
    )
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads((out / "eval_info.json").read_text())


def test_a_finetuned_diffusion_policy_stays_lerobots_and_lerobot_eval_agrees(tmp_path):
    ckpt = save_tiny_checkpoint(tmp_path / "pretrained")
    res = run_cli(finetune_args(ckpt, tmp_path / "ft", 96, f"--seed={FT_SEED}"))
    assert res.returncode == 0, res.stderr[-3000:]
    rows = read_metrics(tmp_path / "ft" / "metrics.csv")
    assert [r["phase"] for r in rows][:2] == ["pretrained", "seed"] and rows[-1]["phase"] == "train"
    assert int(rows[-1]["env_steps"]) >= 96 and int(rows[-1]["updates"]) > 0
    model = tmp_path / "ft" / "checkpoints" / "last" / "pretrained_model"
    config = json.loads((model / "config.json").read_text())
    assert config["type"] == "diffusion" and config["num_inference_steps"] == 5
    # the processors are the pre-trained ones, byte for byte
    for f in sorted(p.name for p in ckpt.iterdir() if p.name.startswith("policy_")):
        assert (model / f).read_bytes() == (ckpt / f).read_bytes(), f
    # LeRobot loads it, and the fine-tune changed its weights
    tuned = DiffusionPolicy.from_pretrained(model)
    before = load_file(ckpt / "model.safetensors")
    after = tuned.state_dict()
    assert before.keys() <= after.keys()
    assert max((after[k] - before[k]).abs().max().item() for k in before) > 0
    # LeRobot's eval_policy on the checkpoint as LeRobot loads it, fed the in-loop evaluation's env seeds and
    # initial noise, scores every episode as the fine-tuner's final evaluation did (one torch thread in
    # every loop here, as the fine-tuner's --finetune.torch_threads=1)
    torch.set_num_threads(1)
    ours, n = float(rows[-1]["eval_success_rate"]), int(rows[-1]["eval_episodes"])
    seed = eval_seed(FT_SEED)
    pre, post = make_pre_post_processors(tuned.config, pretrained_path=model)
    with in_loop_noise(tuned, 4, range(seed, seed + n, 4)):
        info = library_eval(tuned.eval(), pre, post, n, seed, return_episode_data=True)
    assert [e["seed"] for e in info["per_episode"]] == list(range(seed, seed + n))
    assert 0.0 < ours < 1.0, f"a success rate of {ours} cannot show agreement: tune --env.success_distance"
    assert sum(e["success"] for e in info["per_episode"]) == round(ours * n)
    # returns are continuous (negative distances): equal means the same actions in every episode. LeRobot's
    # episode data holds each episode's frames through its done step, then a copy of the last one.
    frames = info["episodes"]
    returns = [frames[NEXT_REWARD][frames["episode_index"] == i][:-1].sum().item() for i in range(n)]
    assert float(rows[-1]["eval_return"]) == pytest.approx(sum(returns) / n, rel=1e-5)
    # stock lerobot-eval gives exactly what LeRobot's eval_policy gives in-process with its seed and settings
    cli = lerobot_eval(model, tmp_path / "eval", n)
    set_seed(EVAL_CLI_SEED)  # lerobot-eval's order: seed, then load the policy (its init draws from the RNG)
    policy = DiffusionPolicy.from_pretrained(model).eval()
    library = library_eval(policy, pre, post, n, EVAL_CLI_SEED)
    assert cli["overall"]["n_episodes"] == n == len(library["per_episode"])
    assert cli["overall"]["pc_success"] == library["aggregated"]["pc_success"]
    # episode by episode: the same successes and the same (continuous) returns
    (task,) = cli["per_task"]
    assert task["metrics"]["successes"] == [e["success"] for e in library["per_episode"]]
    assert task["metrics"]["sum_rewards"] == [e["sum_reward"] for e in library["per_episode"]]
    theirs = cli["overall"]["pc_success"] / 100.0
    assert 0.0 < theirs < 1.0, f"a success rate of {theirs} cannot show agreement"


def library_eval(policy, pre, post, n_episodes: int, seed: int, return_episode_data: bool = False) -> dict:
    """LeRobot's eval_policy in this process, on the env and batch settings `lerobot_eval` gives the CLI."""
    from lerobot_sodp.envs.toy_target import ToyTargetEnvConfig

    env_cfg = ToyTargetEnvConfig(
        obs_dim=STATE_DIM, env_state_dim=ENV_DIM, action_dim=ACTION_DIM, episode_length=8,
        success_distance=0.6, video_episodes=0,
    )  # fmt: skip
    env = make_eval_envs(env_cfg, 4, use_async=False)[env_cfg.task_names()[0]][0]
    env_pre, env_post = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=policy.config)
    try:
        with torch.no_grad():
            return eval_policy(
                env, policy, env_pre, env_post, pre, post, n_episodes, start_seed=seed,
                return_episode_data=return_episode_data,
            )  # fmt: skip
    finally:
        env.close()


def diffusion_cfg(ckpt: Path, out: Path, total: int, resume: bool = False, **overrides):
    """The fine-tune of `finetune_args` as a config, run in this process."""
    from lerobot_sodp.envs.toy_target import ToyTargetEnvConfig
    from lerobot_sodp.finetune.config import FinetuneConfig, FinetunePipelineConfig

    policy = load_policy_config(ckpt, ["--device=cpu"])
    policy.pretrained_path = ckpt
    env = ToyTargetEnvConfig(
        obs_dim=STATE_DIM,
        env_state_dim=ENV_DIM,
        action_dim=ACTION_DIM,
        episode_length=8,
        success_distance=0.6,
    )
    ft = FinetuneConfig(
        n_envs=4, async_envs=False, total_env_steps=total, n_init_episodes=4, minibatch_size=16,
        update_epochs=2, critic_warmup_iterations=0, eval_freq=-1, save_freq=1, torch_threads=1, lr=1e-3,
        target_kl=None, **overrides,
    )  # fmt: skip
    return FinetunePipelineConfig(env=env, policy=policy, finetune=ft, output_dir=out, seed=7, resume=resume)


def test_resume_of_a_diffusion_finetune_gives_the_uninterrupted_runs_metrics(tmp_path):
    """Optimizers, critic, frozen copy, target buffer and RNG come back: the resumed run's rows are the
    uninterrupted run's."""
    from lerobot_sodp.scripts.finetune import finetune

    def run(cfg):  # as the console script runs it (its config judged first)
        finetune(cfg, check_start(cfg))

    ckpt = save_tiny_checkpoint(tmp_path / "pretrained")
    run(diffusion_cfg(ckpt, tmp_path / "full", 128))
    rows = read_metrics(tmp_path / "full" / "metrics.csv")
    stop_at = int(rows[1]["env_steps"])  # stop after the first fine-tune iteration
    run(diffusion_cfg(ckpt, tmp_path / "part", stop_at))
    run(diffusion_cfg(ckpt, tmp_path / "part", 128, resume=True))
    rows_b = read_metrics(tmp_path / "part" / "metrics.csv")
    assert [r["phase"] for r in rows] == ["seed", "train", "train", "train"]
    assert len(rows_b) == len(rows) and float(rows[-1]["loss_ppo"]) != 0.0
    for a, b in zip(rows, rows_b, strict=True):
        for k in a:
            if k in ("env_steps_per_s",) or a[k] == "":
                continue
            if k == "phase":
                assert a[k] == b[k]
            else:
                assert float(b[k]) == pytest.approx(float(a[k]), rel=1e-4, abs=1e-6), k
    model = tmp_path / "part" / "checkpoints" / "last" / "pretrained_model"
    assert json.loads((model / "config.json").read_text())["type"] == "diffusion"


def test_finetune_chain_options_reach_a_diffusion_policys_sampler(tmp_path):
    """--finetune.chain_eta / chain_min_std set the chain of a policy whose config has none; a std floor of
    0 is refused with the flag named."""
    from lerobot_sodp.finetune.config import FinetuneConfig, FinetunePipelineConfig
    from lerobot_sodp.finetune.policies import policy_kind

    ckpt = save_tiny_checkpoint(tmp_path / "pretrained")
    policy_cfg = load_policy_config(ckpt)
    policy_cfg.pretrained_path = ckpt
    kind = policy_kind(policy_cfg)
    assert kind.chain_settings(policy_cfg, FinetuneConfig()) == (1.0, 0.1)
    assert kind.chain_settings(policy_cfg, FinetuneConfig(chain_eta=0.5, chain_min_std=0.2)) == (0.5, 0.2)
    from lerobot_sodp.scripts.finetune import start_run

    run = start_run(diffusion_cfg(ckpt, tmp_path / "run", 32, chain_eta=0.5, chain_min_std=0.2))
    try:
        assert (run.chain.sampler.eta, run.chain.sampler.min_std) == (0.5, 0.2)
        assert run.chain.sampler.executed == slice(N_OBS - 1, N_OBS - 1 + N_ACTION)
        assert run.parts.observation_keys == [OBS_STATE, OBS_ENV_STATE] == run.learner.critic_keys
    finally:
        run.close()

    from lerobot_sodp.envs.toy_target import ToyTargetEnvConfig

    env = ToyTargetEnvConfig(obs_dim=STATE_DIM, env_state_dim=ENV_DIM, action_dim=ACTION_DIM)
    cfg = FinetunePipelineConfig(
        env=env, policy=policy_cfg, finetune=FinetuneConfig(n_envs=2, chain_min_std=0.0), output_dir=tmp_path
    )
    with pytest.raises(ValueError, match=r"--finetune.chain_min_std .* must be > 0"):
        cfg.validate()
    # a policy whose inputs the env does not give is refused before any env starts
    cfg = FinetunePipelineConfig(
        env=ToyTargetEnvConfig(obs_dim=STATE_DIM, action_dim=ACTION_DIM), policy=policy_cfg,
        finetune=FinetuneConfig(n_envs=2), output_dir=tmp_path / "x",
    )  # fmt: skip
    with pytest.raises(
        ValueError, match=r"observation.environment_state: the planner needs \(2,\), which is"
    ):
        cfg.validate()
