"""SODPPolicy: loss, sampling, queues, EMA, save/load and the denoising-chain API."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import make_config
from lerobot.configs import FeatureType, PolicyFeature

from lerobot_sodp.configuration_sodp import SODPConfig
from lerobot_sodp.constants import ACTION, OBS_POINTCLOUD, OBS_STATE
from lerobot_sodp.modeling_sodp import SODPPolicy
from lerobot_sodp.processor_sodp import make_sodp_pre_post_processors


def fixed_batch(cfg: SODPConfig, batch_size: int = 16, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    batch = {
        OBS_STATE: torch.randn(batch_size, cfg.n_obs_steps, 39, generator=g),
        ACTION: torch.rand(batch_size, cfg.horizon, 4, generator=g) * 2 - 1,
    }
    if cfg.pointcloud_feature is not None:
        batch[OBS_POINTCLOUD] = torch.randn(batch_size, cfg.n_obs_steps, 64, 3, generator=g)
    return batch


@pytest.mark.parametrize("denoiser", ["mlp", "unet"])
def test_loss_falls_on_fixed_batch(denoiser):
    torch.manual_seed(0)
    cfg = make_config(denoiser=denoiser, down_dims=(32, 64), use_ema=False)
    policy = SODPPolicy(cfg)
    batch = fixed_batch(cfg)
    opt = torch.optim.Adam(policy.get_optim_params(), lr=1e-3)
    # Fixed noise and timesteps make the loss a deterministic function of the weights.
    torch.manual_seed(1)
    noise, t = torch.randn(16, cfg.horizon, 4), torch.randint(0, cfg.num_train_timesteps, (16,))
    from lerobot_sodp import diffusion

    def loss_now():
        cond = policy.model.encode(batch)
        return diffusion.diffusion_loss(
            policy.model.eps_batched, batch[ACTION], cond, policy.model.schedule, noise, t
        ).mean()

    first = loss_now().item()
    for _ in range(60):
        opt.zero_grad()
        loss_now().backward()
        opt.step()
    assert loss_now().item() < 0.5 * first


def test_forward_returns_scalar_loss_and_checks_action_shape():
    cfg = make_config()
    policy = SODPPolicy(cfg)
    loss, info = policy.forward(fixed_batch(cfg))
    assert loss.ndim == 0 and loss.item() > 0 and info["loss"] == pytest.approx(loss.item())
    bad = fixed_batch(cfg)
    bad[ACTION] = bad[ACTION][:, :3]
    with pytest.raises(ValueError, match=r"horizon=8"):
        policy.forward(bad)


def test_select_action_plans_once_per_chunk_and_executes_in_order(monkeypatch):
    """A spy on the real planner: each chunk it plans is executed step by step, in order, before the next
    is planned, and a reset drops what is left of a chunk."""
    cfg = make_config(n_obs_steps=2, horizon=8, n_action_steps=4)
    policy = SODPPolicy(cfg).eval()
    planned = []
    original = policy.predict_action_chunk

    def spy(batch, noise=None):
        chunk = original(batch, noise)
        planned.append(chunk.clone())
        return chunk

    monkeypatch.setattr(policy, "predict_action_chunk", spy)
    actions = [policy.select_action({OBS_STATE: torch.full((1, 39), float(i))}) for i in range(8)]
    assert len(planned) == 2 and all(c.shape == (1, 4, 4) for c in planned)
    assert not torch.equal(planned[0], planned[1])  # the second chunk is a new plan
    for i, a in enumerate(actions):
        assert torch.equal(a, planned[i // 4][:, i % 4]), i
    policy.select_action({OBS_STATE: torch.zeros(1, 39)})
    policy.reset()
    policy.select_action({OBS_STATE: torch.zeros(1, 39)})
    assert len(planned) == 4  # a chunk after the reset, though 3 actions of the third were left


def test_observation_window_pads_with_first_observation_then_slides():
    cfg = make_config(n_obs_steps=2, n_action_steps=1, horizon=8)
    policy = SODPPolicy(cfg).eval()
    seen = []
    original = policy.inference_net.encode

    def spy(batch):
        seen.append(batch[OBS_STATE].clone())
        return original(batch)

    policy.inference_net.encode = spy
    policy.select_action({OBS_STATE: torch.full((1, 39), 1.0)})
    policy.select_action({OBS_STATE: torch.full((1, 39), 2.0)})
    assert seen[0].shape == (1, 2, 39)
    assert torch.equal(seen[0][0, :, 0], torch.tensor([1.0, 1.0]))
    assert torch.equal(seen[1][0, :, 0], torch.tensor([1.0, 2.0]))


def test_ddim_is_deterministic_given_noise_and_eta_adds_randomness():
    cfg = make_config()
    policy = SODPPolicy(cfg).eval()
    batch = {OBS_STATE: torch.randn(3, 2, 39)}
    noise = torch.randn(3, cfg.horizon, 4)
    a1 = policy.predict_action_chunk(batch, noise=noise)
    a2 = policy.predict_action_chunk(batch, noise=noise)
    assert a1.shape == (3, cfg.n_action_steps, 4)
    assert torch.equal(a1, a2)
    policy.config.ddim_eta = 1.0
    torch.manual_seed(0)
    a3 = policy.predict_action_chunk(batch, noise=noise)
    assert not torch.allclose(a1, a3)


def test_save_load_round_trip_gives_identical_actions(tmp_path):
    cfg = make_config()
    policy = SODPPolicy(cfg)
    policy.update()  # make EMA differ from a fresh init
    policy.save_pretrained(tmp_path)
    loaded = SODPPolicy.from_pretrained(tmp_path)
    assert loaded.config.denoiser == cfg.denoiser and loaded.config.horizon == cfg.horizon
    for a, b in zip(policy.state_dict().values(), loaded.state_dict().values()):
        assert torch.equal(a, b)
    obs = {OBS_STATE: torch.randn(2, 39)}
    outs = []
    for p in (policy.eval(), loaded.eval()):
        p.reset()
        torch.manual_seed(123)
        outs.append(torch.stack([p.select_action(obs) for _ in range(6)]))
    assert torch.equal(outs[0], outs[1])


def test_ema_tracks_weights_and_is_used_for_inference():
    cfg = make_config(ema_decay=0.5, ema_power=10.0)
    policy = SODPPolicy(cfg)
    first = next(policy.model.parameters())
    with torch.no_grad():
        first.add_(1.0)
    policy.update()  # warm-up: the first update copies the weights (decay 0)
    ema_first = next(policy.ema_model.parameters())
    assert torch.equal(ema_first, first)
    before = ema_first.clone()
    with torch.no_grad():
        first.add_(1.0)
    policy.update()  # decay is now capped at 0.5: half way to the trained weights
    assert torch.allclose(ema_first, before + 0.5 * (first - before), atol=1e-6)
    assert policy.inference_net is policy.ema_model
    assert int(policy.ema_updates) == 2
    no_ema = SODPPolicy(make_config(use_ema=False))
    assert no_ema.ema_model is None and no_ema.inference_net is no_ema.model


def test_chain_log_probs_agree_exactly_and_change_with_weights():
    cfg = make_config(chain_eta=1.0, chain_min_std=0.1)
    policy = SODPPolicy(cfg)
    planner = policy.model
    cond = planner.encode({OBS_STATE: torch.randn(5, 2, 39)})
    with torch.no_grad():
        sample = planner.sample_chain(cond, generator=torch.Generator().manual_seed(0))
        recomputed = planner.chain_log_probs(cond, sample.chain)
    steps = cfg.num_inference_steps
    assert sample.chain.shape == (5, steps + 1, cfg.horizon, 4)
    assert sample.log_probs.shape == (5, steps) and torch.isfinite(sample.log_probs).all()
    assert torch.equal(recomputed, sample.log_probs)
    assert torch.equal(sample.actions, sample.chain[:, -1])
    # A subset of steps gives the matching columns.
    tail = planner.chain_log_probs(cond, sample.chain, step_indices=[steps - 2, steps - 1])
    assert torch.equal(tail, sample.log_probs[:, -2:])
    with torch.no_grad():
        for p in policy.model.parameters():
            p.mul_(1.1)
        changed = planner.chain_log_probs(cond, sample.chain)
    assert not torch.allclose(changed, sample.log_probs)


def test_std_floor_bounds_log_prob_of_last_step():
    """The last DDIM step has zero variance; the floor keeps it a proper Gaussian with std = min_std."""
    schedule = SODPPolicy(make_config(chain_min_std=0.1)).model.schedule
    x = torch.randn(2, 8, 4)
    _, std_last = schedule.step_distribution(torch.zeros_like(x), x, 0, -1, eta=1.0, min_std=0.1)
    _, std_mid = schedule.step_distribution(torch.zeros_like(x), x, 90, 80, eta=1.0, min_std=0.1)
    assert std_last == pytest.approx(0.1)
    assert std_mid > 0.1


def test_pointcloud_input_is_encoded_and_not_normalised_by_default():
    cfg = make_config(with_pointcloud=True)
    policy = SODPPolicy(cfg)
    batch = fixed_batch(cfg)
    moved = {**batch, OBS_POINTCLOUD: batch[OBS_POINTCLOUD] + 1.0}
    losses = []
    for b in (batch, batch, moved):  # the same noise and timesteps each time
        torch.manual_seed(0)
        losses.append(policy.forward(b)[0].item())
    assert all(map(math.isfinite, losses)) and losses[0] == losses[1]
    assert losses[2] != losses[0]  # the points reach the loss through the encoder
    stats = {
        OBS_STATE: {"min": torch.zeros(39), "max": torch.ones(39)},
        OBS_POINTCLOUD: {"min": torch.zeros(3), "max": torch.full((3,), 10.0)},
        ACTION: {"min": -torch.ones(4), "max": torch.ones(4)},
    }
    pre, _ = make_sodp_pre_post_processors(cfg, stats)
    points = torch.randn(1, 64, 3)
    out = pre({OBS_STATE: torch.full((1, 39), 0.5), OBS_POINTCLOUD: points})
    assert torch.equal(out[OBS_POINTCLOUD], points)  # raw
    assert torch.allclose(out[OBS_STATE], torch.zeros(1, 39))  # min-max to [-1, 1]
    cfg_norm = make_config(with_pointcloud=True, normalize_pointcloud=True)
    pre_norm, _ = make_sodp_pre_post_processors(cfg_norm, stats)
    out = pre_norm({OBS_STATE: torch.full((1, 39), 0.5), OBS_POINTCLOUD: torch.full((1, 64, 3), 5.0)})
    assert torch.allclose(out[OBS_POINTCLOUD], torch.zeros(1, 64, 3))


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"denoiser": "transformer"}, "denoiser must be one of"),
        ({"n_action_steps": 9}, "n_action_steps"),
        ({"denoiser": "unet", "horizon": 6, "down_dims": (32, 64, 128)}, "multiple of"),
        ({"num_inference_steps": 0}, "num_inference_steps"),
    ],
)
def test_config_rejects_impossible_combinations(overrides, message):
    with pytest.raises(ValueError, match=message):
        make_config(**overrides)


def test_validate_features_names_the_problem():
    no_obs = SODPConfig(
        device="cpu",
        input_features={"observation.images.top": PolicyFeature(type=FeatureType.VISUAL, shape=(3, 8, 8))},
        output_features={ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(4,))},
    )
    with pytest.raises(ValueError, match="at least one usable observation"):
        SODPPolicy(no_obs)
    bad_action = make_config()
    bad_action.output_features = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(4, 2))}
    with pytest.raises(ValueError, match=r"'action' must have shape \(A,\), got \(4, 2\)"):
        SODPPolicy(bad_action)
    bad_pc = make_config()
    bad_pc.input_features[OBS_POINTCLOUD] = PolicyFeature(type=FeatureType.STATE, shape=(64, 4))
    with pytest.raises(ValueError, match=r"\(N, 3\) or \(N, 6\), got \(64, 4\)"):
        SODPPolicy(bad_pc)
