"""The fine-tune objective on hand-made numbers and on a real (randomly initialised) SODP policy: no envs."""

import copy
import math

import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature

from lerobot_sodp.configuration_sodp import SODPConfig
from lerobot_sodp.constants import ACTION, OBS_STATE
from lerobot_sodp.finetune import advantages as adv_lib
from lerobot_sodp.finetune import objectives as obj
from lerobot_sodp.finetune.buffers import TargetBuffer, episode_segments
from lerobot_sodp.finetune.chain import FineTunedChain
from lerobot_sodp.modeling_sodp import SODPPolicy

OBS_DIM, ACT_DIM = 5, 2


@pytest.fixture
def policy() -> SODPPolicy:
    torch.manual_seed(0)
    cfg = SODPConfig(
        input_features={OBS_STATE: PolicyFeature(type=FeatureType.STATE, shape=(OBS_DIM,))},
        output_features={ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(ACT_DIM,))},
        device="cpu",
        mlp_hidden_dim=32,
        mlp_n_layers=1,
        state_encoder_dims=(16,),
        diffusion_step_embed_dim=16,
    )
    return SODPPolicy(cfg)


def _obs(batch: int, policy: SODPPolicy) -> dict:
    return {OBS_STATE: torch.randn(batch, policy.config.n_obs_steps, OBS_DIM)}


def _perturb(net: torch.nn.Module, scale: float = 0.05) -> None:
    with torch.no_grad():
        for p in net.parameters():
            p.add_(scale * torch.randn_like(p))


def test_ppo_loss_value_and_gradient_sign():
    old = torch.zeros(2, 3)
    new = torch.zeros(2, 3, requires_grad=True)
    adv = torch.tensor([2.0, -1.0])
    loss, stats = obj.ppo_loss(new, old, adv, clip_eps=0.2)
    # rho = 1 everywhere: loss = mean_b mean_k (-A_b) = -(2 - 1) / 2
    assert loss.item() == pytest.approx(-0.5)
    assert stats["ratio_mean"] == pytest.approx(1.0) and stats["approx_kl"] == pytest.approx(0.0)
    assert stats["clipfrac"] == 0.0
    loss.backward()
    # Descending the loss raises the log-prob of the positive-advantage chunk and lowers the negative one.
    assert (new.grad[0] < 0).all() and (new.grad[1] > 0).all()
    assert new.grad[0, 0].item() == pytest.approx(-2.0 / 6) and new.grad[1, 0].item() == pytest.approx(
        1.0 / 6
    )


def test_ppo_loss_clips_beyond_the_trust_region():
    old = torch.zeros(1, 1)
    new = torch.full((1, 1), 0.5, requires_grad=True)  # rho = e^0.5 > 1 + eps
    loss, stats = obj.ppo_loss(new, old, torch.tensor([1.0]), clip_eps=0.2)
    assert loss.item() == pytest.approx(-1.2)  # max(-rho, -1.2) = -1.2
    assert stats["clipfrac"] == 1.0
    loss.backward()
    assert new.grad.item() == 0.0  # clipped: no incentive to move further


def test_whiten_and_gae_by_hand():
    w = adv_lib.whiten(torch.tensor([1.0, 2.0, 3.0]))
    assert w.mean().item() == pytest.approx(0.0, abs=1e-6) and w.std().item() == pytest.approx(1.0, abs=1e-5)
    rewards = torch.tensor([[1.0], [1.0]])
    values = torch.tensor([[0.5], [0.5]])
    ends = torch.tensor([[False], [True]])
    next_values = torch.tensor([[0.5], [0.0]])  # t=1 terminated: nothing after it
    adv, ret = adv_lib.gae(rewards, values, next_values, ends, gamma=0.9, lam=1.0)
    # t=1: delta = 1 - 0.5; t=0: 1 + 0.9*0.5 - 0.5 + 0.9*0.5
    assert adv[1, 0].item() == pytest.approx(0.5)
    assert adv[0, 0].item() == pytest.approx(1.0 + 0.45 - 0.5 + 0.45)
    assert torch.allclose(ret, adv + values)


def test_truncation_bootstraps_and_termination_does_not():
    """Two envs, two chunks; env 0's episode hits its time limit in chunk 0 (its last window is worth 10),
    env 1's truly terminates there. Chunk 1 starts a new episode in both; the rollout ends after it
    (V = 4)."""
    values = torch.tensor([[1.0, 1.0], [2.0, 2.0]])
    final_values = torch.tensor([[10.0, 10.0], [0.0, 0.0]])
    truncated = torch.tensor([[True, False], [False, False]])
    terminated = torch.tensor([[False, True], [False, False]])
    nxt = adv_lib.next_state_values(values, torch.tensor([4.0, 4.0]), final_values, terminated, truncated)
    assert nxt.tolist() == [[10.0, 0.0], [4.0, 4.0]]
    rewards = torch.ones(2, 2)
    adv, ret = adv_lib.gae(rewards, values, nxt, terminated | truncated, gamma=0.5, lam=0.9)
    # chunk 0: r + 0.5 * V(next) - V, and the lambda-sum stops at the episode end in both envs
    assert adv[0].tolist() == pytest.approx([1 + 0.5 * 10 - 1, 1 + 0 - 1])
    assert adv[1].tolist() == pytest.approx([1 + 0.5 * 4 - 2] * 2)
    # the same rollout read as "every episode end is terminal" (the old behaviour) loses env 0's bootstrap
    as_terminal = adv_lib.next_state_values(
        values, torch.tensor([4.0, 4.0]), final_values, terminated | truncated, torch.zeros_like(truncated)
    )
    assert as_terminal[0, 0].item() == 0.0


def test_return_scaler_divides_by_the_running_std_of_the_discounted_return():
    scaler = adv_lib.ReturnScaler(gamma=0.5)
    rewards = torch.tensor([[2.0], [2.0], [2.0]])
    ends = torch.tensor([[False], [True], [False]])
    scaler.update(rewards, ends)
    returns = torch.tensor([2.0, 3.0, 2.0])  # 2, 0.5*2+2, restarted after the episode end: 2
    assert scaler.mean == pytest.approx(returns.mean().item())
    assert scaler.var == pytest.approx(returns.var(unbiased=False).item())
    assert scaler.scale(torch.tensor([1.0])).item() == pytest.approx(1 / math.sqrt(scaler.var + 1e-8))
    # moments merge over rollouts like one pass over all of them
    more = torch.tensor([[5.0], [1.0], [0.0]])
    scaler.update(more, torch.zeros_like(ends))
    every = torch.cat([returns, torch.tensor([5.0, 3.5, 1.75])])
    assert scaler.var == pytest.approx(every.var(unbiased=False).item(), rel=1e-6)
    clone = adv_lib.ReturnScaler(gamma=0.5)
    clone.load_state_dict(scaler.state_dict())
    assert clone.std == scaler.std and clone.count == 6


def test_denoising_clip_schedule_and_discount():
    clip = obj.denoising_clip_schedule(4, clip_eps=0.1, clip_eps_base=0.01, rate=3.0)
    assert clip[0].item() == pytest.approx(0.01) and clip[-1].item() == pytest.approx(0.1)
    assert bool((clip[1:] > clip[:-1]).all())
    t = 1 / 3
    assert clip[1].item() == pytest.approx(0.01 + 0.09 * (math.exp(3 * t) - 1) / (math.exp(3) - 1), rel=1e-5)
    assert obj.denoising_clip_schedule(1, 0.1, 0.01, 3.0).tolist() == pytest.approx([0.1])
    assert obj.denoising_discount(3, 0.5).tolist() == [0.25, 0.5, 1.0]


def test_gamma_denoising_and_per_step_clip_change_the_loss_as_stated():
    old = torch.zeros(1, 3)
    new = torch.zeros(1, 3, requires_grad=True)
    weights = obj.denoising_discount(3, 0.5)
    loss, _ = obj.ppo_loss(new, old, torch.tensor([1.0]), 0.2, step_weights=weights)
    # rho = 1: loss = -mean_k A * w_k
    assert loss.item() == pytest.approx(-(0.25 + 0.5 + 1.0) / 3)
    loss.backward()
    assert new.grad[0].tolist() == pytest.approx([-0.25 / 3, -0.5 / 3, -1.0 / 3])
    # a per-step clip: the same ratio e^0.05 is inside step 1's range (0.1) and beyond step 0's (0.01)
    moved = torch.full((1, 2), 0.05, requires_grad=True)
    loss, stats = obj.ppo_loss(moved, torch.zeros(1, 2), torch.tensor([1.0]), torch.tensor([0.01, 0.1]))
    assert loss.item() == pytest.approx(-(1.01 + math.exp(0.05)) / 2, rel=1e-6)
    assert stats["clipfrac"] == 0.5
    loss.backward()
    assert moved.grad[0, 0].item() == 0.0 and moved.grad[0, 1].item() < 0


def test_executed_slice_mask_keeps_only_the_executed_actions(policy):
    cfg = policy.config
    mask = torch.zeros(cfg.horizon, 1)
    mask[cfg.executed_slice] = 1.0
    assert cfg.executed_slice == slice(cfg.n_obs_steps - 1, cfg.n_obs_steps - 1 + cfg.n_action_steps)
    executed = FineTunedChain(policy.model, log_prob_mask=mask)
    whole = FineTunedChain(policy.model)
    assert (
        executed.log_prob_dims == cfg.n_action_steps * ACT_DIM
        and whole.log_prob_dims == cfg.horizon * ACT_DIM
    )
    obs = _obs(3, policy)
    chains, old = executed.sample(obs)
    # the recorded log-probs equal the recomputed ones, and are the masked part of the whole-chunk ones
    assert torch.allclose(executed.log_probs(obs, chains), old, atol=1e-4)
    full = whole.log_probs(obs, chains)
    assert not torch.allclose(full, old)
    # moving a non-executed action of a^0 changes the whole-chunk log-prob only
    edited = chains.clone()
    edited[:, -1, -1] += 0.5  # the chunk's last step is never executed (horizon 8, executed 1..4)
    assert torch.allclose(executed.log_probs(obs, edited), old, atol=1e-4)
    assert not torch.allclose(whole.log_probs(obs, edited), full, atol=1e-3)


def test_ratio_is_one_before_the_first_update(policy):
    chain = FineTunedChain(policy.model)
    torch.manual_seed(1)
    obs = _obs(6, policy)
    chains, old = chain.sample(obs)
    assert chains.shape == (6, policy.config.num_inference_steps + 1, policy.config.horizon, ACT_DIM)
    # recomputed in a different minibatch composition, as the update does
    idx = torch.tensor([4, 1, 3])
    new = chain.log_probs({k: v[idx] for k, v in obs.items()}, chains[idx])
    assert torch.allclose((new - old[idx]).exp(), torch.ones_like(new), atol=1e-4)


def test_bc_loss_equals_the_pretraining_loss(policy):
    batch = {**_obs(8, policy), ACTION: torch.randn(8, policy.config.horizon, ACT_DIM)}
    torch.manual_seed(3)
    pre, _ = policy.forward(batch)
    torch.manual_seed(3)
    bc = obj.bc_loss(policy.model, {OBS_STATE: batch[OBS_STATE]}, batch[ACTION])
    assert bc.item() == pytest.approx(pre.item(), rel=1e-6)


def test_kl_regulariser_is_zero_at_the_reference_and_pulls_back_after_drift(policy):
    chain = FineTunedChain(policy.model)
    obs = _obs(4, policy)
    chains, _ = chain.sample(obs)
    # every (sample, fine-tuned step) pair, as the update's minibatches hold them
    n_ft = len(chain.ft_indices)
    sample_of, k = torch.arange(4).repeat_interleave(n_ft), torch.arange(n_ft).repeat(4)
    pair_obs = {key: v[sample_of] for key, v in obs.items()}
    x_t = chains[sample_of, torch.tensor(chain.ft_indices)[k]]

    def pair_kl():
        return obj.pair_kl_to_reference(
            policy.model, chain.frozen, pair_obs, x_t, chain.step_t[k], chain.step_t_prev[k]
        )

    kl0 = pair_kl()
    assert kl0.item() == pytest.approx(0.0, abs=1e-8)
    _perturb(policy.model)
    kl = pair_kl()
    assert kl.item() > 0
    # its scale: a mean per action dim and per denoising step, like the PPO term and L_BC
    cfg = policy.config
    cond, ref_cond = policy.model.encode(obs), chain.frozen.encode(obs)
    by_hand = []
    schedule = policy.model.schedule
    for i, (t, t_prev) in enumerate(schedule.step_pairs(cfg.num_inference_steps)):
        x = chains[:, i]
        step = [
            schedule.step_distribution(net.eps(x, t, c), x, t, t_prev, cfg.chain_eta, cfg.chain_min_std)
            for net, c in ((policy.model, cond), (chain.frozen, ref_cond))
        ]
        (mean, std), (ref_mean, _) = step
        by_hand.append(((mean - ref_mean) ** 2 / (2 * std**2)).mean())
    assert kl.item() == pytest.approx(torch.stack(by_hand).mean().item(), rel=1e-5)
    kl.backward()
    grads = [p.grad for p in policy.model.parameters() if p.grad is not None]
    assert grads and any(g.abs().sum() > 0 for g in grads)
    assert all(p.grad is None for p in chain.frozen.parameters())


def test_ft_denoising_steps_runs_early_steps_with_the_frozen_copy(policy):
    chain = FineTunedChain(policy.model, ft_denoising_steps=2)
    assert chain.ft_indices == [8, 9] and chain.n_frozen_steps == 8
    _perturb(policy.model)  # the fine-tuned copy now differs from the frozen one
    obs = _obs(3, policy)
    torch.manual_seed(5)
    chains, log_probs = chain.sample(obs)
    torch.manual_seed(5)
    frozen_only = chain.frozen.sample_chain(chain.frozen.encode(obs)).chain
    # same noise: a^K .. a^2 come from the frozen copy, the last two states from the fine-tuned one
    assert torch.equal(chains[:, :9], frozen_only[:, :9])
    assert not torch.allclose(chains[:, 10], frozen_only[:, 10])
    assert log_probs.shape == (3, 2)
    # gradients of the PPO log-probs reach the fine-tuned copy only
    chain.log_probs(obs, chains).sum().backward()
    assert all(p.grad is None for p in chain.frozen.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.model.parameters())


def test_target_buffer_fifo_bound_and_round_trip():
    buf = TargetBuffer(5, {OBS_STATE: (2, 3)}, (4, 2))
    for i in range(3):  # three episodes of 2 pairs each, tagged by value
        buf.add_episode({OBS_STATE: torch.full((2, 2, 3), float(i))}, torch.full((2, 4, 2), float(i)))
    assert len(buf) == 5 and buf.n_episodes_added == 3
    tags = sorted(buf.chunks[:, 0, 0].tolist())
    assert tags == [0.0, 1.0, 1.0, 2.0, 2.0]  # the oldest pair was dropped first
    clone = TargetBuffer(5, {OBS_STATE: (2, 3)}, (4, 2))
    clone.load_state_dict(copy.deepcopy(buf.state_dict()))
    assert torch.equal(clone.chunks, buf.chunks) and clone.next == buf.next
    obs, chunks = clone.sample(7)
    assert obs[OBS_STATE].shape == (7, 2, 3) and chunks.shape == (7, 4, 2)
    with pytest.raises(ValueError, match="observation keys"):
        buf.add_episode({"observation.other": torch.zeros(1, 2, 3)}, torch.zeros(1, 4, 2))
    with pytest.raises(ValueError, match="empty"):
        TargetBuffer(2, {OBS_STATE: (2, 3)}, (4, 2)).sample(1)


def test_episode_segments_find_successful_episodes_only():
    # env 0: episode [0, 2) fails, episode [2, 4) succeeds at t=3 and ends; env 1: one cut episode, success
    # at t=1
    dones = torch.tensor([[False, False], [True, False], [False, False], [True, False]])
    success = torch.tensor([[False, False], [False, True], [False, False], [True, False]])
    segs = episode_segments(dones, success)
    assert segs == [(0, 0, 2, False, True), (0, 2, 4, True, True), (1, 0, 4, True, False)]


def test_log_prob_scale_makes_the_ratio_per_dimension():
    """reduction=mean: the ratio of a 32-dim chunk is exp(mean log-ratio), so the clip acts per dimension."""
    old = torch.zeros(2, 3)
    new = torch.full((2, 3), 3.2, requires_grad=True)  # summed log-ratio 3.2 over 32 dims = 0.1 per dim
    adv = torch.tensor([1.0, -1.0])
    _, summed = obj.ppo_loss(new, old, adv, clip_eps=0.2)
    loss, mean = obj.ppo_loss(new, old, adv, clip_eps=0.2, log_prob_scale=1 / 32)
    assert summed["ratio_mean"] == pytest.approx(math.exp(3.2), rel=1e-5)
    assert mean["ratio_mean"] == pytest.approx(math.exp(0.1), rel=1e-5)
    assert summed["clipfrac"] == 1.0 and mean["clipfrac"] == 0.0  # exp(0.1) = 1.105 is inside [0.8, 1.2]
    loss.backward()
    assert new.grad[0].lt(0).all() and new.grad[1].gt(0).all()  # unclipped: gradient follows the advantage


def test_bc_with_a_partial_fine_tuned_chain_is_warned_about():
    from lerobot_sodp.finetune.config import FinetuneConfig, partial_chain_bc_warning

    warning = partial_chain_bc_warning(FinetuneConfig(reg="bc", ft_denoising_steps=2), 10)
    assert "ft_denoising_steps=2 of 10" in warning and "first 8 denoising steps" in warning
    assert partial_chain_bc_warning(FinetuneConfig(reg="bc"), 10) is None  # all steps fine-tuned
    assert partial_chain_bc_warning(FinetuneConfig(reg="bc", ft_denoising_steps=10), 10) is None
    assert partial_chain_bc_warning(FinetuneConfig(reg="none", ft_denoising_steps=2), 10) is None  # PPO only
