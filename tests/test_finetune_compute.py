"""What the fine-tuner's compute options do: pair minibatches, bf16, DDIM steps, KL control, DPPO's guards and
the budget that counts every env step (toy env, the real trainer on a real lerobot-train checkpoint)."""

import logging
import math

import pytest
import torch
from helpers import make_cfg

from lerobot_sodp import diffusion
from lerobot_sodp.finetune import objectives as obj
from lerobot_sodp.finetune.metrics import read_metrics
from lerobot_sodp.finetune.paths import last_checkpoint_dir
from lerobot_sodp.finetune.precision import has_native_bf16, resolve_precision
from lerobot_sodp.finetune.run import FinetuneRun
from lerobot_sodp.finetune.storage import RolloutPairs
from lerobot_sodp.finetune.trainer import compute_advantages, rollout, train, update_step
from lerobot_sodp.scripts.finetune import start_run

# bf16 against fp32 on the same pairs: bounds on the per-dimension log-ratio error, above what the real
# planner measured (docs/benchmarks.md, "Fine-tune precision", where it is set against each step's clip
# range).
BF16_LOG_RATIO_MAX = 0.02
BF16_LOG_RATIO_MEAN = 0.003


def _all_pairs(trainer: FinetuneRun):
    """The last rollout per chunk (obs, chains, old log-probs) and as every (chunk, fine-tuned step) pair."""
    st = trainer.storage
    obs = {k: v.flatten(0, 1) for k, v in st.obs.items()}
    p = RolloutPairs(st, trainer.chain.ft_indices).all()
    old = st.log_probs.flatten(0, 1)
    return obs, st.chains.flatten(0, 1), old, p.chunk, p.step, p.obs, p.x_t, p.x_next


def test_pair_minibatches_give_the_loss_and_gradient_of_the_per_step_loop(pretrained, tmp_path):
    # fp32: the claim is exact algebra (bf16's rounding differs with the batch layout)
    cfg = make_cfg(
        pretrained, tmp_path / "run", reg="none", clip_eps=0.05, clip_eps_base=0.01, precision="fp32"
    )
    trainer = start_run(cfg)
    try:
        rollout(trainer)
        obs, chains, old, chunk, k, pair_obs, x_t, x_next = _all_pairs(trainer)
        adv = torch.randn(old.shape[0])
        learner = trainer.learner
        with torch.no_grad():  # a moved policy, so that some ratios are clipped and the check has teeth
            for p in trainer.policy.model.parameters():
                p.add_(0.02 * torch.randn_like(p))
        losses, grads = {}, {}
        for layout in ("per_step", "pairs"):
            trainer.learner.optimizers["planner"].zero_grad(set_to_none=True)
            if layout == "per_step":
                new = trainer.chain.log_probs(obs, chains)  # one denoiser call per step
                loss, stats = obj.ppo_loss(new, old, adv, learner.clip_eps, learner.log_prob_scale,
                                           step_weights=learner.step_weights)  # fmt: skip
            else:
                new = trainer.chain.pair_log_probs(pair_obs, x_t, x_next, k)  # one call for all pairs
                loss, stats = obj.ppo_loss(new, old[chunk, k], adv[chunk] * learner.step_weights[k],
                                           learner.clip_eps[k], learner.log_prob_scale)  # fmt: skip
            loss.backward()
            losses[layout] = (loss.item(), stats["clipfrac"])
            grads[layout] = torch.cat([p.grad.flatten() for p in trainer.policy.model.parameters()])
        assert 0 < losses["pairs"][1] < 1  # some pairs clipped, some not
        assert losses["pairs"][0] == pytest.approx(losses["per_step"][0], rel=1e-5, abs=1e-7)
        assert losses["pairs"][1] == losses["per_step"][1]
        assert torch.allclose(grads["pairs"], grads["per_step"], rtol=1e-4, atol=1e-7)
    finally:
        trainer.close()


def test_minibatch_size_counts_pairs(pretrained, tmp_path):
    steps = {}
    for size in (8, 40):
        trainer = start_run(make_cfg(pretrained, tmp_path / f"m{size}", reg="none", minibatch_size=size))
        try:
            rollout(trainer)
            adv, ret, _ = compute_advantages(trainer)
            steps[size] = update_step(trainer, adv, ret)["updates"]
            pairs = trainer.storage.log_probs.numel()
        finally:
            trainer.close()
    assert steps == {8: 2 * math.ceil(pairs / 8), 40: 2 * math.ceil(pairs / 40)}  # 2 epochs


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_precision_sets_the_denoiser_dtype_of_the_update(pretrained, tmp_path, precision):
    trainer = start_run(make_cfg(pretrained, tmp_path / "run", reg="bc", precision=precision))
    seen = set()
    hook = trainer.policy.model.denoiser.register_forward_hook(lambda _m, _i, out: seen.add(out.dtype))
    try:
        rollout(trainer)
        st = trainer.storage
        trainer.target.add_episode(
            trainer.tasks[0], {k: v[:, 0] for k, v in st.obs.items()}, st.chains[:, 0, -1]
        )
        rollout_dtypes, seen = set(seen), set()
        adv, ret, _ = compute_advantages(trainer)
        update_step(trainer, adv, ret)
        expected = {torch.bfloat16 if precision == "bf16" else torch.float32}
        assert seen == expected  # PPO and BC alike
        assert rollout_dtypes == {torch.float32}  # the sampler runs fp32 whatever the update's precision
        # the master weights, the optimizer state and the stored log-probs stay fp32
        assert all(p.dtype == torch.float32 for p in trainer.learner.planner_params)
        state = trainer.learner.optimizers["planner"].state_dict()["state"]
        assert state and all(s["exp_avg"].dtype == torch.float32 for s in state.values())
        assert st.log_probs.dtype == torch.float32
    finally:
        hook.remove()
        trainer.close()


def test_bf16_log_ratios_stay_within_the_measured_error_of_fp32(pretrained, tmp_path):
    runs = {}
    for precision in ("fp32", "bf16"):
        trainer = start_run(make_cfg(pretrained, tmp_path / precision, reg="none", precision=precision))
        try:
            torch.manual_seed(3)
            rollout(trainer)
            runs[precision] = (trainer, _all_pairs(trainer))
        finally:
            trainer.close()
    fp32, bf16 = runs["fp32"][0], runs["bf16"][0]
    _, _, old32, chunk, k, pair_obs, x_t, x_next = runs["fp32"][1]
    with torch.no_grad():  # the same fp32-sampled pairs under both precisions
        lp32 = fp32.chain.pair_log_probs(pair_obs, x_t, x_next, k)
        lp16 = bf16.chain.pair_log_probs(pair_obs, x_t, x_next, k)
    err = (lp16 - lp32).abs() * fp32.learner.log_prob_scale
    assert 0 < err.max() <= BF16_LOG_RATIO_MAX and err.mean() <= BF16_LOG_RATIO_MEAN
    # small against the one clip range (0.05) of these toy runs
    assert err.max() < fp32.learner.clip_eps.min() / 2
    # the fp32 rollout's old log-probs against a bf16 update in another minibatch layout: the first epoch's
    # ratios start at 1 within the same error
    perm = torch.randperm(len(k))[:37]
    with torch.no_grad():
        sub_obs = {key: v[perm] for key, v in pair_obs.items()}
        new = bf16.chain.pair_log_probs(sub_obs, x_t[perm], x_next[perm], k[perm])
    ratio = ((new - old32[chunk[perm], k[perm]]) * bf16.learner.log_prob_scale).exp()
    assert torch.allclose(ratio, torch.ones_like(ratio), atol=math.exp(BF16_LOG_RATIO_MAX) - 1)
    assert not torch.allclose(ratio, torch.ones_like(ratio), atol=1e-6)  # bf16 did change the rounding


def test_precision_auto_follows_the_hardware():
    cpu = torch.device("cpu")
    assert resolve_precision("auto", cpu) == ("bf16" if has_native_bf16(cpu) else "fp32")
    assert resolve_precision("fp32", cpu) == "fp32" and resolve_precision("bf16", cpu) == "bf16"
    with pytest.raises(ValueError, match="precision must be one of"):
        resolve_precision("fp16", cpu)


def test_the_fine_tuner_flushes_denormals(pretrained, tmp_path):
    tiny = torch.tensor([1e-40], dtype=torch.float32)  # a subnormal fp32 number
    assert (tiny * 1.0).item() != 0.0  # kept before the run (the conftest fixture resets the flag)
    trainer = start_run(make_cfg(pretrained, tmp_path / "run"))
    try:
        assert (tiny * 1.0).item() == 0.0
    finally:
        trainer.close()


def test_target_kl_stops_the_update_at_the_first_minibatch_beyond_it(pretrained, tmp_path):
    rows = {}
    for target_kl in (None, 1e-6):
        trainer = start_run(make_cfg(pretrained, tmp_path / f"kl{target_kl}", reg="none", lr=3e-2,
                                     update_epochs=4, target_kl=target_kl))  # fmt: skip
        try:
            rollout(trainer)
            adv, ret, _ = compute_advantages(trainer)
            rows[target_kl] = update_step(trainer, adv, ret)
            planned = 4 * math.ceil(trainer.storage.log_probs.numel() / 16)
        finally:
            trainer.close()
    assert rows[None]["updates"] == planned and rows[None]["kl_stop"] == 0
    assert rows[None]["approx_kl"] > 1e-6  # the forced large step moves the policy beyond the target
    # the first minibatch (ratio 1, KL 0) steps; the second sees the moved policy and stops the update there
    assert rows[1e-6]["kl_stop"] == 1 and 1 <= rows[1e-6]["updates"] < planned


def test_ddim_steps_sets_the_chain_length_the_log_and_the_saved_planner(pretrained, tmp_path, caplog):
    for ddim, states in ((3, 4), (None, 11)):  # None: the planner's own 10 steps
        out = tmp_path / f"d{ddim}"
        with caplog.at_level(logging.INFO, logger="lerobot_sodp.finetune"):
            trainer = start_run(make_cfg(pretrained, out, reg="none", ddim_steps=ddim, total_env_steps=16,
                                         eval_freq=0, n_eval_episodes=1))  # fmt: skip
        try:
            assert trainer.chain.num_steps == states - 1 and len(trainer.chain.ft_indices) == states - 1
            train(trainer)
            assert trainer.storage.chains.shape[2] == states
        finally:
            trainer.close()
        assert f"chain of {states - 1} DDIM steps (the planner's own: 10)" in caplog.text
        saved = last_checkpoint_dir(out) / "pretrained_model" / "config.json"
        assert f'"num_inference_steps": {states - 1}' in saved.read_text()
        rows = read_metrics(out / "metrics.csv")
        assert rows[0]["phase"] == "pretrained" and rows[0]["eval_success_rate"] != ""  # at that step count
        caplog.clear()


def test_noise_clip_bounds_every_sampled_step(pretrained, tmp_path):
    shares = {}
    for clip in (None, 0.5):
        # fp32: the mean recomputed here is then exactly the sampler's
        trainer = start_run(
            make_cfg(pretrained, tmp_path / f"c{clip}", reg="none", noise_clip=clip, precision="fp32")
        )
        try:
            rollout(trainer)
            _, _, _, chunk, k, pair_obs, x_t, x_next = _all_pairs(trainer)
            model, cfg = trainer.policy.model, trainer.policy.config
            t, t_prev = trainer.chain.step_t[k], trainer.chain.step_t_prev[k]
            with torch.no_grad():
                eps = model.eps_batched(x_t, t, model.encode(pair_obs))
                mean, std = model.schedule.pair_distribution(
                    eps, x_t, t, t_prev, cfg.chain_eta, cfg.chain_min_std
                )
            z = ((x_next - mean) / std).abs()
            shares[clip] = (z.max().item(), (z > 0.5 + 1e-3).float().mean().item())
        finally:
            trainer.close()
    assert shares[0.5][0] <= 0.5 + 1e-3 and shares[None][1] > 0.3


def test_logprob_min_floors_each_dimension(pretrained, tmp_path):
    x, mean = torch.tensor([[0.0, 3.0]]), torch.zeros(1, 2)
    plain = diffusion.gaussian_log_prob(x, mean, 1.0)
    floored = diffusion.gaussian_log_prob(x, mean, 1.0, clamp=(-2.0, None))
    assert plain.item() == pytest.approx(-0.5 * 9 - math.log(2 * math.pi))
    assert floored.item() == pytest.approx(-0.5 * math.log(2 * math.pi) - 2.0)
    stored = {}
    for floor in (None, -0.5):  # -0.5 binds on most dims of the toy planner's steps
        trainer = start_run(make_cfg(pretrained, tmp_path / f"f{floor}", reg="none", logprob_min=floor))
        try:
            torch.manual_seed(0)
            rollout(trainer)
            st = trainer.storage
            stored[floor] = (st.log_probs.clone(), st.chains.clone(), 1 / trainer.learner.log_prob_scale)
        finally:
            trainer.close()
    (free, chains, dims), (bounded, same_chains, _) = stored[None], stored[-0.5]
    assert torch.equal(chains, same_chains)  # the floor does not change sampling, only the log-probs
    assert (bounded >= -0.5 * dims - 1e-4).all() and (bounded > free + 1e-4).any()


def test_seeding_counts_inside_the_budget_and_fits_the_critic(pretrained, tmp_path):
    """Nothing succeeds (success_distance 0): seeding would go on to max_init_episodes, but the budget ends
    it; a run without a target buffer gets exactly the same env interactions."""
    finals = {}
    for reg in ("bc", "none"):
        out = tmp_path / reg
        cfg = make_cfg(pretrained, out, reg=reg, n_envs=4, n_init_episodes=2, max_init_episodes=100,
                       total_env_steps=64, env_kwargs={"success_distance": 0.0})  # fmt: skip
        trainer = start_run(cfg)
        try:
            critic = [p.detach().clone() for p in trainer.learner.critic_params]
            planner = [p.detach().clone() for p in trainer.learner.planner_params]
            train(trainer)
            finals[reg] = trainer.counters
            if reg == "bc":  # seeding only, yet the critic learned from those rollouts
                learner = trainer.learner
                assert not all(torch.equal(a, b) for a, b in zip(critic, learner.critic_params, strict=True))
                assert all(torch.equal(a, b) for a, b in zip(planner, learner.planner_params, strict=True))
        finally:
            trainer.close()
        rows = read_metrics(out / "metrics.csv")
        if reg == "bc":
            assert [r["phase"] for r in rows] == ["seed", "seed"] and all(r["loss_value"] != "" for r in rows)
    assert finals["bc"].env_steps == finals["none"].env_steps == 64
    assert finals["bc"].seed_env_steps == 64 and finals["none"].seed_env_steps == 0


def test_clip_schedule_interpolates_at_its_rate():
    fast = obj.denoising_clip_schedule(5, 0.05, 0.01, rate=3.0)
    slow = obj.denoising_clip_schedule(5, 0.05, 0.01, rate=0.5)
    mid = 0.01 + 0.04 * (math.exp(1.5) - 1) / (math.exp(3.0) - 1)
    assert fast[0].item() == pytest.approx(0.01) and fast[-1].item() == pytest.approx(0.05)
    assert fast[2].item() == pytest.approx(mid) and slow[2].item() > fast[2].item()


def test_bad_compute_options_are_refused_with_the_flag_named(pretrained, tmp_path):
    from lerobot_sodp.finetune.config import FinetuneConfig

    for bad, match in (
        ({"precision": "fp16"}, "--finetune.precision must be one of"),
        ({"ddim_steps": 0}, "--finetune.ddim_steps must be >= 1"),
        ({"noise_clip": 0.0}, "--finetune.noise_clip must be > 0"),
        ({"target_kl": -1.0}, "--finetune.target_kl must be > 0"),
        ({"adam_eps": 0.0}, "--finetune.adam_eps must be > 0"),
    ):
        with pytest.raises(ValueError, match=match):
            FinetuneConfig(**bad)
    cfg = make_cfg(pretrained, tmp_path / "a", ddim_steps=101)
    with pytest.raises(ValueError, match=r"ddim_steps must be in \[1, num_train_timesteps=100\]"):
        cfg.validate()
    cfg = make_cfg(pretrained, tmp_path / "b", ddim_steps=4, ft_denoising_steps=5)
    with pytest.raises(ValueError, match="ft_denoising_steps=5 exceeds the chain's 4 DDIM steps"):
        cfg.validate()


def test_the_final_evaluation_runs_final_eval_episodes_and_says_so(pretrained, tmp_path, caplog):
    out = tmp_path / "run"
    cfg = make_cfg(pretrained, out, reg="none", total_env_steps=64, eval_freq=1, n_eval_episodes=1,
                   final_eval_episodes=3)  # fmt: skip
    trainer = start_run(cfg)
    try:
        with caplog.at_level(logging.INFO, logger="lerobot_sodp.finetune"):
            train(trainer)
    finally:
        trainer.close()
    rows = read_metrics(out / "metrics.csv")
    assert [r["eval_episodes"] for r in rows] == ["1", "1", "3"]  # pre-trained, during the run, final
    assert "(3 episodes)" in caplog.text and "success_rate=" in caplog.text
