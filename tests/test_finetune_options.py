"""Each fine-tune option acts as its flag says: every test compares what the real trainer computes with what
the option's value implies, so an option the code ignored would fail it (toy env, a real lerobot-train
checkpoint)."""

import contextlib
import logging
import math

import pytest
import torch
from helpers import HUNG_WORKER_S, make_cfg
from torch import nn

from lerobot_sodp.finetune import objectives as obj
from lerobot_sodp.finetune import trainer as trainer_loop
from lerobot_sodp.finetune.advantages import critic_values
from lerobot_sodp.finetune.run import FinetuneRun
from lerobot_sodp.finetune.trainer import (
    add_successes,
    compute_advantages,
    iterate,
    regulariser_data,
    rollout,
    update_step,
)
from lerobot_sodp.finetune.update import apply_gradients, regulariser_loss
from lerobot_sodp.scripts.finetune import start_run


@contextlib.contextmanager
def finetuner(pretrained, out, **ft):
    trainer = start_run(make_cfg(pretrained, out, **ft))
    try:
        yield trainer
    finally:
        trainer.close()


def _fill_target(trainer: FinetuneRun) -> None:
    """Env 0's chunks of the last rollout join the target buffer, so that BC has data."""
    st = trainer.storage
    trainer.target.add_episode(trainer.tasks[0], {k: v[:, 0] for k, v in st.obs.items()}, st.chains[:, 0, -1])


def _norm(params) -> float:
    return float(torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in params if p.grad is not None])))


def _env0_losses(trainer: FinetuneRun) -> tuple[torch.Tensor, torch.Tensor]:
    """The PPO loss and the critic's loss on env 0's chunks of the last rollout, as the update forms them."""
    adv, ret, _ = compute_advantages(trainer)
    st = trainer.storage
    obs = {k: v[:, 0] for k, v in st.obs.items()}
    new = trainer.chain.log_probs(obs, st.chains[:, 0])
    learner = trainer.learner
    ppo, _ = obj.ppo_loss(new, st.log_probs[:, 0], adv[:, 0], learner.clip_eps, learner.log_prob_scale)
    feats = obj.StateCritic.features(obs, trainer.policy.config.state_input_keys)
    return ppo, (trainer.learner.critic(feats) - ret[:, 0]).pow(2).mean()


def _next_state_values(trainer: FinetuneRun, values: torch.Tensor) -> torch.Tensor:
    """V of the state each chunk led to, for a rollout of one truncated episode per env: V(obs[t+1]) inside
    it, V(its last window) after the last chunk."""
    st = trainer.storage
    assert st.truncated[-1].all() and not st.truncated[:-1].any() and not st.terminated.any()
    critic, keys = trainer.learner.critic, trainer.learner.critic_keys
    final = critic_values(critic, keys, trainer.obs_shapes, trainer.device, st.final_obs)
    return torch.cat([values[1:], final[-1:]])


def test_reg_weight_weighs_the_regulariser_in_the_planner_loss(pretrained, tmp_path):
    """The planner's loss (the one back-propagated, logged as loss_total) is L_ppo + reg_weight * L_reg."""
    for weight in (0.25, 4.0):
        with finetuner(pretrained, tmp_path / f"w{weight}", reg="bc", reg_weight=weight, update_epochs=1,
                       precision="fp32") as trainer:  # fmt: skip
            rollout(trainer)
            _fill_target(trainer)
            adv, ret, _ = compute_advantages(trainer)
            stats = update_step(trainer, adv, ret)
        assert stats["reg_updates"] > 0 and stats["loss_reg"] > 0
        expected = stats["loss_ppo"] + weight * stats["loss_reg"]
        assert stats["loss_total"] == pytest.approx(expected, rel=1e-5, abs=1e-7)
        # with the weight ignored the total would be L_ppo + L_reg, well outside that tolerance
        assert abs(stats["loss_total"] - (stats["loss_ppo"] + stats["loss_reg"])) > 0.1 * stats["loss_reg"]


def test_bc_weight_is_a_deprecated_alias_of_reg_weight(caplog):
    """`--finetune.bc_weight` (a config written before the rename) still sets the weight, with a warning;
    the parsed config then holds reg_weight alone, and a bc_weight that contradicts reg_weight is refused."""
    import draccus

    from lerobot_sodp.finetune.checkpoint import config_record
    from lerobot_sodp.finetune.config import FinetuneConfig

    with caplog.at_level(logging.WARNING, logger="lerobot_sodp.finetune.config"):
        old = draccus.parse(FinetuneConfig, args=["--bc_weight=0.3"])
    assert old.reg_weight == draccus.parse(FinetuneConfig, args=["--reg_weight=0.3"]).reg_weight == 0.3
    assert old.bc_weight is None and config_record(old)["reg_weight"] == 0.3
    assert "--finetune.bc_weight is deprecated" in caplog.text and "reg_weight=0.3" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="lerobot_sodp.finetune.config"):
        FinetuneConfig(reg_weight=0.3)
        FinetuneConfig(reg_weight=0.3, bc_weight=0.3)  # the same value twice: no conflict
    assert caplog.text.count("deprecated") == 1
    with pytest.raises(ValueError, match="bc_weight=0.3 and --finetune.reg_weight=0.5 disagree"):
        FinetuneConfig(reg_weight=0.5, bc_weight=0.3)


def test_logprob_reduction_takes_the_ratio_over_the_mean_or_the_sum_of_the_dims(pretrained, tmp_path):
    """The same moved policy on the same rollout: `sum` gives log-ratios exactly log_prob_dims times those of
    `mean` in the update's PPO term."""
    runs = {}
    for reduction in ("mean", "sum"):
        with finetuner(pretrained, tmp_path / reduction, reg="none", logprob_reduction=reduction,
                       update_epochs=1, minibatch_size=10_000, precision="fp32") as trainer:  # fmt: skip
            rollout(trainer)
            torch.manual_seed(0)
            with torch.no_grad():
                for p in trainer.policy.model.parameters():
                    p.add_(0.02 * torch.randn_like(p))
            adv, ret, _ = compute_advantages(trainer)
            stats = update_step(trainer, adv, ret)  # one minibatch: its ratios are pre-step
            runs[reduction] = (stats, trainer.chain.log_prob_dims, trainer.storage.chains.clone())
    (mean, dims, chains), (summed, _, same_chains) = runs["mean"], runs["sum"]
    assert torch.equal(chains, same_chains) and dims == 16  # the executed 4 steps x 4 action dims
    for key in ("ratio_min", "ratio_max"):
        assert abs(math.log(mean[key])) > 1e-3
        assert math.log(summed[key]) == pytest.approx(dims * math.log(mean[key]), rel=1e-4)


@pytest.mark.parametrize(("reg_batch_size", "chunks"), [(None, 4), (7, 7)])
def test_reg_batch_size_is_the_chunks_of_a_bc_batch(pretrained, tmp_path, reg_batch_size, chunks):
    """BC's denoiser call takes reg_batch_size chunks; unset, a PPO minibatch's 40 pairs / 10 steps."""
    with finetuner(pretrained, tmp_path / "run", reg="bc", reg_batch_size=reg_batch_size,
                   minibatch_size=40) as trainer:  # fmt: skip
        rollout(trainer)
        _fill_target(trainer)
        seen = []
        hook = trainer.policy.model.denoiser.register_forward_hook(lambda _m, args, _o: seen.append(args[0]))
        try:
            data = regulariser_data(trainer)
            loss = regulariser_loss(trainer.ft.reg, trainer.chain, data, None, trainer.device)
        finally:
            hook.remove()
    assert loss.item() > 0
    assert [x.shape[0] for x in seen] == [chunks]


def test_target_size_caps_the_target_buffer_at_its_newest_pairs(pretrained, tmp_path):
    """Four successful 2-chunk episodes (8 pairs): a buffer of 3 keeps the 3 newest, one of 100 all."""
    for size in (3, 100):
        with finetuner(pretrained, tmp_path / f"s{size}", reg="bc", target_size=size) as trainer:
            rollout(trainer)
            st = trainer.storage
            st.chunk_success[:] = True
            # env by env: env 3's episode is the last one added
            add_successes(trainer.target, trainer.env_tasks, st, trainer.ft.target_until_success)
            buffer = trainer.target.buffers["toy"]
            assert buffer.capacity == size and len(trainer.target) == min(size, 8)
            if size == 3:
                newest = [st.chains[1, 2, -1], st.chains[0, 3, -1], st.chains[1, 3, -1]]
                assert all(any(torch.equal(c, kept) for kept in buffer.chunks) for c in newest)


def test_update_threads_sets_the_threads_of_the_update_phase_only(pretrained, tmp_path):
    """The denoiser's calls with grad (the update) run on update_threads threads, the rollout's on
    torch_threads, and the update leaves torch_threads set."""
    for threads in (None, 2):
        # one minibatch step is enough to see the thread count the update runs with
        with finetuner(pretrained, tmp_path / f"t{threads}", reg="none", torch_threads=1,
                       update_threads=threads, update_epochs=1, minibatch_size=999) as trainer:  # fmt: skip
            seen = {True: set(), False: set()}
            hook = trainer.policy.model.denoiser.register_forward_hook(
                lambda *_, seen=seen: seen[torch.is_grad_enabled()].add(torch.get_num_threads())
            )
            try:
                row = iterate(trainer)
            finally:
                hook.remove()
            assert row["updates"] > 0
            assert seen == {False: {1}, True: {threads or 1}}
            assert torch.get_num_threads() == 1


def test_max_grad_norm_clips_the_planner_and_the_critic_gradients(pretrained, tmp_path):
    """After the step, each network's gradient has norm max_grad_norm (it was larger before the clip)."""
    for max_norm in (1e-3, 1e-2):
        with finetuner(pretrained, tmp_path / f"n{max_norm}", max_grad_norm=max_norm,
                       precision="fp32") as trainer:  # fmt: skip
            rollout(trainer)
            norms = apply_gradients(trainer.learner, *_env0_losses(trainer), trainer.ft.max_grad_norm)
            learner = trainer.learner
            for name, params in (("planner", learner.planner_params), ("critic", learner.critic_params)):
                assert norms[f"{name}_grad_norm"] > 2 * max_norm  # the clip binds
                assert _norm(params) == pytest.approx(max_norm, rel=1e-3)


def test_max_env_restarts_bounds_the_restarts_of_crashed_workers(pretrained, tmp_path):
    """One worker crash: allowed one restart, the rollout is redone; allowed none, the run stops."""
    for limit in (0, 1):
        marker = tmp_path / f"crashed{limit}"
        with finetuner(pretrained, tmp_path / f"r{limit}", reg="none", n_envs=2, async_envs=True,
                       env_timeout_s=HUNG_WORKER_S, max_env_restarts=limit,
                       env_kwargs={"crash_at_step": 6, "crash_marker": str(marker)}) as trainer:  # fmt: skip
            if limit == 0:
                with pytest.raises(RuntimeError, match=r"failed 1 times \(--finetune.max_env_restarts=0\)"):
                    rollout(trainer)
            else:
                episodes = rollout(trainer)
                assert len(episodes) == 2 and int(trainer.storage.env_steps.sum()) == 16
            assert marker.exists() and trainer.counters.env_restarts == 1


@pytest.mark.parametrize(("n_eval_envs", "envs", "reach"), [(None, 2, 0.0), (3, 3, 100.0)])
def test_n_eval_envs_sets_the_evaluation_envs(pretrained, tmp_path, n_eval_envs, envs, reach):
    """Unset: min(n_envs=4, n_eval_episodes=2) envs; set: that many, still scoring n_eval_episodes. A
    success distance no action reaches (0) scores 0, one every action reaches (100) scores 1 at the
    first step of each episode."""
    with finetuner(pretrained, tmp_path / "run", reg="none", n_eval_episodes=2, n_eval_envs=n_eval_envs,
                   env_kwargs={"success_distance": reach}) as trainer:  # fmt: skip
        result = trainer_loop.evaluate(trainer)
        assert trainer.eval_env.num_envs == envs and len(trainer.eval_env_tasks) == envs
    assert result["eval_episodes"] == 2 and result["eval_success_rate"] == (1.0 if reach else 0.0)
    assert (result["eval_return"] > -reach) if reach else (result["eval_return"] < 0)


def test_critic_lr_is_the_step_of_the_critic_optimizer(pretrained, tmp_path):
    """Adam's first step moves each weight by at most its lr, the largest moves by about lr: the critic's by
    critic_lr, while the planner keeps lr."""
    for critic_lr in (3e-3, 3e-2):
        with finetuner(pretrained, tmp_path / f"lr{critic_lr}", reg="none", critic_lr=critic_lr) as trainer:
            assert [g["lr"] for g in trainer.learner.optimizers["critic"].param_groups] == [critic_lr]
            assert [g["lr"] for g in trainer.learner.optimizers["planner"].param_groups] == [1e-4]
            rollout(trainer)
            before = [p.detach().clone() for p in trainer.learner.critic_params]
            _, critic_loss = _env0_losses(trainer)
            assert apply_gradients(trainer.learner, None, critic_loss, trainer.ft.max_grad_norm) is not None
            params = trainer.learner.critic_params
            moves = torch.cat([(p - b).abs().flatten() for p, b in zip(params, before)])
        assert moves.max().item() == pytest.approx(critic_lr, rel=1e-3)
        assert moves.max().item() <= critic_lr * (1 + 1e-5)


def test_adam_eps_is_the_epsilon_of_the_planner_step(pretrained, tmp_path):
    """A fresh Adam's first step moves each planner weight by lr * |g| / (|g| + adam_eps) for its (clipped)
    gradient g: about lr everywhere at a small eps, scaled down where |g| is small at a large one; the
    critic keeps its own epsilon."""
    for eps in (1e-5, 1e-2):
        with finetuner(
            pretrained, tmp_path / f"eps{eps}", reg="none", adam_eps=eps, precision="fp32"
        ) as trainer:
            assert [g["eps"] for g in trainer.learner.optimizers["planner"].param_groups] == [eps]
            assert [g["eps"] for g in trainer.learner.optimizers["critic"].param_groups] == [1e-5]
            rollout(trainer)
            params = trainer.learner.planner_params
            before = [p.detach().clone() for p in params]
            ppo_loss, _ = _env0_losses(trainer)
            assert apply_gradients(trainer.learner, ppo_loss, None, trainer.ft.max_grad_norm) is not None
            grads = torch.cat([p.grad.abs().flatten() for p in params])
            moves = torch.cat([(p - b).abs().flatten() for p, b in zip(params, before)])
            sizes = torch.cat([b.abs().flatten() for b in before])
        lr = trainer.ft.lr
        expected = lr * grads / (grads + eps)
        # the move is read back as a float32 difference: within two ulps of the weight it was added to
        tolerance = 1e-4 * expected + 2 * torch.finfo(torch.float32).eps * sizes.clamp(min=1e-3)
        assert ((moves - expected).abs() <= tolerance).all()
        median_move = moves[grads > 0].median().item()
        assert (median_move > 0.5 * lr) if eps == 1e-5 else (median_move < 0.1 * lr)


def test_critic_hidden_dim_is_the_width_of_the_critic(pretrained, tmp_path):
    """Three hidden layers of critic_hidden_dim units over the flattened state window, then one value."""
    for hidden in (8, 24):
        with finetuner(pretrained, tmp_path / f"h{hidden}", reg="none", critic_hidden_dim=hidden) as trainer:
            linears = [m for m in trainer.learner.critic.modules() if isinstance(m, nn.Linear)]
            in_dim = trainer.policy.config.n_obs_steps * 39
            assert [(m.in_features, m.out_features) for m in linears] == [
                (in_dim, hidden), (hidden, hidden), (hidden, hidden), (hidden, 1)
            ]  # fmt: skip
            stepped = trainer.learner.optimizers["critic"].param_groups[0]["params"]
            owned = trainer.learner.critic.parameters()
            assert sum(p.numel() for p in stepped) == sum(p.numel() for p in owned)
            rollout(trainer)
            _, _, values = compute_advantages(trainer)
            assert values.shape == trainer.storage.rewards.shape


def test_gae_lambda_sets_the_returns_the_critic_fits(pretrained, tmp_path):
    """lambda=0: the one-step target r + gamma V(s'); lambda=1: the discounted return, bootstrapped from the
    truncated episode's last window (4 chunks per episode, no running reward scale)."""
    for lam in (0.0, 1.0):
        with finetuner(pretrained, tmp_path / f"l{lam}", reg="none", gae_lambda=lam,
                       running_reward_scale=False, env_kwargs={"episode_length": 16}) as trainer:  # fmt: skip
            rollout(trainer)
            _, ret, values = compute_advantages(trainer)
            rewards, gamma = trainer.storage.rewards, trainer.ft.gamma
            nxt = _next_state_values(trainer, values)
        one_step = rewards + gamma * nxt
        discounted = one_step.clone()
        for t in reversed(range(len(rewards) - 1)):
            discounted[t] = rewards[t] + gamma * discounted[t + 1]
        assert (discounted - one_step).abs().max() > 1e-2  # the two lambdas mean different targets here
        assert torch.allclose(ret, one_step if lam == 0.0 else discounted, atol=1e-5)


@pytest.mark.parametrize("reward_scale", [0.5, 3.0])
def test_reward_scale_multiplies_the_chunk_reward(pretrained, tmp_path, reward_scale):
    """lambda=0 and no running scale: the critic's target is reward_scale * r + gamma V(s')."""
    with finetuner(pretrained, tmp_path / "run", reg="none", reward_scale=reward_scale, gae_lambda=0.0,
                   running_reward_scale=False) as trainer:  # fmt: skip
        rollout(trainer)
        _, ret, values = compute_advantages(trainer)
        rewards = trainer.storage.rewards
        target = ret - trainer.ft.gamma * _next_state_values(trainer, values)
    assert rewards.abs().min() > 0.1  # the toy env's reward is minus a distance: never near 0
    assert torch.allclose(target, reward_scale * rewards, atol=1e-5)


def test_reward_scale_acts_with_the_running_scale_too(pretrained, tmp_path):
    """With the default running return scale, the constant still scales the critic's targets: it is applied
    after the running std (as DPPO), where a constant applied before would cancel."""
    targets, rewards = {}, {}
    for scale in (1.0, 3.0):
        with finetuner(
            pretrained, tmp_path / f"s{scale}", reg="none", reward_scale=scale, gae_lambda=0.0
        ) as trainer:
            assert trainer.ft.running_reward_scale
            rollout(trainer)
            _, ret, values = compute_advantages(trainer)
            rewards[scale] = trainer.storage.rewards.clone()
            targets[scale] = ret - trainer.ft.gamma * _next_state_values(trainer, values)
    assert torch.equal(rewards[1.0], rewards[3.0])  # same seed: the same rollout
    assert not torch.allclose(targets[1.0], rewards[1.0], atol=1e-3)  # the running scale did act
    assert torch.allclose(targets[3.0], 3.0 * targets[1.0], atol=1e-5)


def test_clip_eps_rate_shapes_the_clip_range_between_the_first_and_last_step(pretrained, tmp_path):
    """The trainer's per-step clip range (noisiest first) is DPPO's exponential interpolation at
    clip_eps_rate: base + (eps - base) (e^(rate i/(K'-1)) - 1) / (e^rate - 1), i = 0..K'-1."""
    eps, base = 0.2, 0.02
    schedules = {}
    for rate in (0.5, 6.0):
        with finetuner(pretrained, tmp_path / f"r{rate}", reg="none", clip_eps=eps, clip_eps_base=base,
                       clip_eps_rate=rate) as trainer:  # fmt: skip
            schedules[rate] = trainer.learner.clip_eps.tolist()
            n = len(trainer.chain.ft_indices)
        assert n == 10
        expected = [
            base + (eps - base) * (math.exp(rate * i / (n - 1)) - 1) / (math.exp(rate) - 1) for i in range(n)
        ]
        assert schedules[rate] == pytest.approx(expected, rel=1e-5)
    # a slow rate is near linear, a fast one stays near the base until the last steps
    assert schedules[0.5][n // 2] > 0.08 and schedules[6.0][n // 2] < 0.04
