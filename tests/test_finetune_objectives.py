"""The fine-tune objective on hand-made numbers and on a real (randomly initialised) SODP policy: no envs."""

import copy
import math

import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature

from lerobot_sodp.configuration_sodp import SODPConfig
from lerobot_sodp.constants import ACTION, OBS_STATE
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
    w = obj.whiten(torch.tensor([1.0, 2.0, 3.0]))
    assert w.mean().item() == pytest.approx(0.0, abs=1e-6) and w.std().item() == pytest.approx(1.0, abs=1e-5)
    rewards = torch.tensor([[1.0], [1.0]])
    values = torch.tensor([[0.5], [0.5]])
    dones = torch.tensor([[False], [True]])
    adv, ret = obj.gae(rewards, values, dones, next_value=torch.tensor([10.0]), gamma=0.9, lam=1.0)
    # t=1 ends the episode: delta = 1 - 0.5 (the 10.0 bootstrap is cut); t=0: 1 + 0.9*0.5 - 0.5 + 0.9*0.5
    assert adv[1, 0].item() == pytest.approx(0.5)
    assert adv[0, 0].item() == pytest.approx(1.0 + 0.45 - 0.5 + 0.45)
    assert torch.allclose(ret, adv + values)


def test_ratio_is_one_before_the_first_update(policy):
    chain = FineTunedChain(policy)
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
    bc = obj.bc_loss(policy, policy.model, {OBS_STATE: batch[OBS_STATE]}, batch[ACTION])
    assert bc.item() == pytest.approx(pre.item(), rel=1e-6)


def test_kl_regulariser_is_zero_at_the_reference_and_pulls_back_after_drift(policy):
    chain = FineTunedChain(policy)
    obs = _obs(4, policy)
    chains, _ = chain.sample(obs)
    kl0 = obj.step_kl_to_reference(policy, policy.model, chain.frozen, obs, chains, chain.ft_indices)
    assert kl0.item() == pytest.approx(0.0, abs=1e-8)
    _perturb(policy.model)
    kl = obj.step_kl_to_reference(policy, policy.model, chain.frozen, obs, chains, chain.ft_indices)
    assert kl.item() > 0
    kl.backward()
    grads = [p.grad for p in policy.model.parameters() if p.grad is not None]
    assert grads and any(g.abs().sum() > 0 for g in grads)
    assert all(p.grad is None for p in chain.frozen.parameters())


def test_ft_denoising_steps_runs_early_steps_with_the_frozen_copy(policy):
    chain = FineTunedChain(policy, ft_denoising_steps=2)
    assert chain.ft_indices == [8, 9] and chain.n_frozen_steps == 8
    _perturb(policy.model)  # the fine-tuned copy now differs from the frozen one
    obs = _obs(3, policy)
    torch.manual_seed(5)
    chains, log_probs = chain.sample(obs)
    torch.manual_seed(5)
    frozen_only = policy.sample_chain(policy.encode_observations(obs, chain.frozen), net=chain.frozen).chain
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
