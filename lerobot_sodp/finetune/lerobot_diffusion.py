"""A LeRobot `DiffusionPolicy`'s chain as a `finetune.chain.Denoiser`, on the policy's own parts.

The condition is `DiffusionModel._prepare_global_conditioning`, the network `DiffusionModel.unet`, the loss
`DiffusionModel.compute_loss`, the noise levels the scheduler's own `alphas_cumprod` and clip range; a
DDIM scheduler's chain is DDIM with eta, a DDPM scheduler's the DDPM posterior (`NoiseSchedule.posterior`).
`prediction_type=sample` outputs are turned into the epsilon they imply, so the one reverse step of
`lerobot_sodp.diffusion` serves both prediction types: with eta = 0 (DDIM) or the scheduler's own noise
(DDPM) the chain is `DiffusionPolicy.predict_action_chunk`'s (tests/test_finetune_diffusion.py). Nothing of
LeRobot's model is copied: the module holds the policy's `DiffusionModel` itself, so its parameters are the
policy's and `save_pretrained` writes them.
"""

from __future__ import annotations

import copy

import torch
from torch import Tensor, nn

from lerobot_sodp.constants import ACTION
from lerobot_sodp.diffusion import NoiseSchedule

# diffusers scheduler class -> the reverse step of `lerobot_sodp.diffusion` it takes
SCHEDULER_POSTERIORS = {"DDIMScheduler": "ddim", "DDPMScheduler": "ddpm"}
PREDICTION_TYPES = ("epsilon", "sample")


def schedule_of(scheduler, num_steps: int) -> NoiseSchedule:
    """The `NoiseSchedule` of a diffusers DDIM/DDPM scheduler as LeRobot builds it, or a ValueError naming the
    setting this chain does not reproduce."""
    name = type(scheduler).__name__
    if name not in SCHEDULER_POSTERIORS:
        raise ValueError(f"noise scheduler {name} is not supported: {sorted(SCHEDULER_POSTERIORS)}")
    conf = scheduler.config
    if conf.prediction_type not in PREDICTION_TYPES:
        raise ValueError(
            f"--policy.prediction_type={conf.prediction_type} is not supported: one of {PREDICTION_TYPES}"
        )
    # settings the chain's reverse step assumes (LeRobot leaves them at diffusers' defaults)
    assumed = {"thresholding": False}
    if name == "DDIMScheduler":
        assumed["set_alpha_to_one"] = True
    else:
        assumed["variance_type"] = "fixed_small"
    for key, expected in assumed.items():
        if conf.get(key, expected) != expected:
            raise ValueError(f"{name} with {key}={conf.get(key)} is not supported (expected {expected})")
    schedule = NoiseSchedule(
        clip_sample=bool(conf.clip_sample),
        clip_sample_range=float(conf.clip_sample_range),
        posterior=SCHEDULER_POSTERIORS[name],
        alphas_cumprod=scheduler.alphas_cumprod,
    )
    probe = copy.deepcopy(scheduler)
    probe.set_timesteps(num_steps)
    theirs = [int(t) for t in probe.timesteps]
    if theirs != schedule.timesteps(num_steps):
        raise ValueError(
            f"{name}.set_timesteps({num_steps}) gives timesteps {theirs}; the fine-tuned chain takes "
            f"{schedule.timesteps(num_steps)} (timestep_spacing='leading', steps_offset=0)"
        )
    return schedule


class DiffusionDenoiser(nn.Module):
    """`encode` / `eps` / `eps_batched` / `loss` of a LeRobot `DiffusionModel` (the policy's `.diffusion`)."""

    def __init__(self, model: nn.Module, num_steps: int):
        super().__init__()
        config = model.config
        if config.image_features:
            raise ValueError(
                f"the DiffusionPolicy reads camera images {sorted(config.image_features)}: "
                "lerobot-sodp-finetune fine-tunes state-based policies (observation.state and "
                "observation.environment_state)"
            )
        self.diffusion = model
        self.schedule = schedule_of(model.noise_scheduler, num_steps)
        self.predicts_sample = model.noise_scheduler.config.prediction_type == "sample"
        self._chunk_shape = (config.horizon, config.action_feature.shape[0])

    @property
    def chunk_shape(self) -> tuple[int, int]:
        return self._chunk_shape

    def encode(self, obs: dict[str, Tensor]) -> Tensor:
        """Normalised observation windows (B, n_obs_steps, ...) -> the UNet's global condition."""
        return self.diffusion._prepare_global_conditioning(obs)

    def eps_batched(self, sample: Tensor, t: Tensor, cond: Tensor) -> Tensor:
        """The noise the UNet predicts (or implies, for `prediction_type=sample`) at timesteps t (B,)."""
        out = self.diffusion.unet(sample, t, global_cond=cond)
        if not self.predicts_sample:
            return out
        abar = self.schedule.alphas_cumprod.to(sample.device)[t].view(-1, *([1] * (sample.ndim - 1)))
        return (sample - abar.sqrt() * out.float()) / (1.0 - abar).sqrt()

    def eps(self, sample: Tensor, t: int, cond: Tensor) -> Tensor:
        timesteps = torch.full((sample.shape[0],), t, device=sample.device, dtype=torch.long)
        return self.eps_batched(sample, timesteps, cond)

    def loss(self, obs: dict[str, Tensor], chunks: Tensor) -> Tensor:
        """LeRobot's own training loss on (observation window, chunk) pairs: the BC regulariser."""
        pad = torch.zeros(chunks.shape[:2], dtype=torch.bool, device=chunks.device)
        return self.diffusion.compute_loss({**obs, ACTION: chunks, "action_is_pad": pad})
