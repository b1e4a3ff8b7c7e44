"""SODPConfig: `--policy.type=sodp`.

A conditional diffusion planner over action chunks (SODP, arXiv 2409.19949; docs/method.md §2): no task id, no
language and no return conditioning. Inputs are state vectors (`observation.state`,
`observation.environment_state`) and/or a DP3-style point cloud (`observation.pointcloud`, (N, 3) or (N, 6)).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

from lerobot.configs import FeatureType, NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig, DiffuserSchedulerConfig

from lerobot_sodp.constants import OBS_ENV_STATE, OBS_POINTCLOUD, OBS_STATE

DENOISERS = ("unet", "mlp")
BETA_SCHEDULES = ("squaredcos_cap_v2", "linear", "scaled_linear")


@PreTrainedConfig.register_subclass("sodp")
@dataclass
class SODPConfig(PreTrainedConfig):
    # Observation steps the planner conditions on (the chunk starts at the oldest of them, LeRobot's Diffusion
    # Policy convention).
    n_obs_steps: int = 2
    # Length of the predicted action chunk.
    horizon: int = 8
    # Actions of each chunk executed before the next is planned, starting at the current step.
    n_action_steps: int = 4

    # Normalisation per feature type (VISUAL, STATE, ENV, ACTION): LeRobot's NormalizationMode names.
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.MEAN_STD,
            "STATE": NormalizationMode.MIN_MAX,
            "ENV": NormalizationMode.MIN_MAX,
            "ACTION": NormalizationMode.MIN_MAX,
        }
    )
    # Point clouds are world-frame xyz already cropped to a workspace box, so by default they are fed raw, as
    # in DP3. True min-max normalises them per coordinate like any STATE feature (LeRobot's default).
    normalize_pointcloud: bool = False

    # Hidden and output widths of the state encoder MLP (DP3's sizes): each state vector S -> ... -> last dim.
    state_encoder_dims: tuple[int, ...] = (64, 64)
    # Per-point MLP widths of the DP3 point-cloud encoder, max-pooled over points.
    pointcloud_encoder_dims: tuple[int, ...] = (64, 128, 256)
    # Width of the point-cloud embedding after the encoder's projection.
    pointcloud_out_dim: int = 64
    # Use xyz only even when the dataset stores (N, 6) xyz+rgb points.
    pointcloud_use_rgb: bool = False

    # Denoiser: "mlp" (residual MLP over the flattened chunk, DPPO's choice for state inputs; the CPU default:
    # ~1.5M parameters, < 2 ms per executed action on one core) or "unet" (FiLM-conditioned 1-D temporal UNet;
    # DP3's "simple" sizes below, ~12M parameters, for GPUs: see policies/sodp_metaworld_unet.json).
    denoiser: str = "mlp"
    # mlp: width of the residual blocks.
    mlp_hidden_dim: int = 384
    # mlp: number of residual blocks.
    mlp_n_layers: int = 4
    # unet: channels of each down-sampling level.
    down_dims: tuple[int, ...] = (128, 256, 384)
    # unet: 1-D convolution kernel size.
    kernel_size: int = 5
    # unet: GroupNorm groups.
    n_groups: int = 8
    # Width of the diffusion-step (timestep) embedding.
    diffusion_step_embed_dim: int = 128
    # unet: FiLM predicts a scale and a bias from the conditioning (False: a bias only).
    use_film_scale_modulation: bool = True

    # Diffusion steps of training (epsilon prediction, DDPM).
    num_train_timesteps: int = 100
    # Noise schedule: squaredcos_cap_v2 (cosine), linear or scaled_linear.
    beta_schedule: str = "squaredcos_cap_v2"
    # First beta of the linear schedules.
    beta_start: float = 0.0001
    # Last beta of the linear schedules.
    beta_end: float = 0.02
    # Clip the predicted clean chunk to [-clip_sample_range, clip_sample_range] at every step.
    clip_sample: bool = True
    # Bound of that clip (actions are min-max normalised to [-1, 1]).
    clip_sample_range: float = 1.0

    # Inference: DDIM over `num_inference_steps` evenly spaced steps; eta=0 is deterministic given the noise.
    num_inference_steps: int = 10
    # DDIM's eta at inference (0: deterministic given the initial noise).
    ddim_eta: float = 0.0
    # Stochastic sampler used to record denoising chains for RL fine-tuning: DDIM with this eta and a floor on
    # the per-step std so exploration never vanishes (DPPO uses 0.1).
    chain_eta: float = 1.0
    # Floor on that sampler's per-denoising-step std (> 0: PPO needs the last step's log-prob).
    chain_min_std: float = 0.1

    # EMA of the weights, used for inference (its decay warms up with `ema_power`, below).
    use_ema: bool = True
    # Largest EMA decay.
    ema_decay: float = 0.995
    # Warm-up power: the decay at step t is min(ema_decay, 1 - (1 + t)^-ema_power).
    ema_power: float = 0.75

    # Training presets (lerobot-train's optimizer/scheduler come from here; set them as --policy.*).
    optimizer_lr: float = 1e-4
    # AdamW betas.
    optimizer_betas: tuple[float, float] = (0.95, 0.999)
    # AdamW epsilon.
    optimizer_eps: float = 1e-8
    # AdamW weight decay.
    optimizer_weight_decay: float = 1e-6
    # Gradient-norm clip of pre-training.
    optimizer_grad_clip_norm: float = 10.0
    # Learning-rate schedule (diffusers' get_scheduler name), after the warm-up.
    scheduler_name: str = "cosine"
    # Linear warm-up steps of the learning rate.
    scheduler_warmup_steps: int = 500

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.denoiser not in DENOISERS:
            raise ValueError(f"--policy.denoiser must be one of {DENOISERS}, got '{self.denoiser}'.")
        if self.beta_schedule not in BETA_SCHEDULES:
            raise ValueError(
                f"--policy.beta_schedule must be one of {BETA_SCHEDULES}, got '{self.beta_schedule}'."
            )
        if self.n_obs_steps < 1 or self.horizon < 1 or self.n_action_steps < 1:
            raise ValueError("n_obs_steps, horizon and n_action_steps must all be >= 1.")
        if self.n_action_steps > self.horizon - self.n_obs_steps + 1:
            raise ValueError(
                f"n_action_steps ({self.n_action_steps}) must be <= horizon - n_obs_steps + 1 "
                f"({self.horizon - self.n_obs_steps + 1}): the chunk starts at the oldest observation."
            )
        if self.denoiser == "unet":
            factor = 2 ** (len(self.down_dims) - 1)
            if self.horizon % factor != 0:
                raise ValueError(
                    f"horizon ({self.horizon}) must be a multiple of 2**(len(down_dims)-1) = {factor} "
                    "for the UNet; "
                    "change --policy.down_dims or --policy.horizon, or use --policy.denoiser=mlp."
                )
        if not 1 <= self.num_inference_steps <= self.num_train_timesteps:
            raise ValueError(
                f"num_inference_steps must be in [1, num_train_timesteps={self.num_train_timesteps}], "
                f"got {self.num_inference_steps}."
            )
        if self.chain_min_std < 0 or self.ddim_eta < 0 or self.chain_eta < 0:
            raise ValueError("ddim_eta, chain_eta and chain_min_std must be >= 0.")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay}.")

    @property
    def executed_slice(self) -> slice:
        """The steps of a predicted chunk that run in the env: it starts at the oldest observation step."""
        start = self.n_obs_steps - 1
        return slice(start, start + self.n_action_steps)

    # lerobot-train's EpisodeAwareSampler drops these last frames of each episode (no full chunk after them).
    @property
    def drop_n_last_frames(self) -> int:
        return max(self.horizon - self.n_action_steps - self.n_obs_steps + 1, 0)

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> DiffuserSchedulerConfig:
        return DiffuserSchedulerConfig(name=self.scheduler_name, num_warmup_steps=self.scheduler_warmup_steps)

    @property
    def pointcloud_feature(self):
        return (self.input_features or {}).get(OBS_POINTCLOUD)

    @property
    def state_input_keys(self) -> list[str]:
        """The vector observations the planner conditions on, in a fixed order."""
        feats = self.input_features or {}
        return [k for k in (OBS_STATE, OBS_ENV_STATE) if k in feats]

    def validate_features(self) -> None:
        """Reject inputs the planner cannot use, naming the feature and the expected shape.

        Camera images are not an SODP input (state or point clouds only): a dataset with nothing else is
        refused, and next to a state or a point cloud they are ignored with a warning.
        """
        inputs = self.input_features or {}
        feats = {k: ft for k, ft in inputs.items() if ft.type is not FeatureType.VISUAL}
        cameras = sorted(k for k, ft in inputs.items() if ft.type is FeatureType.VISUAL)
        if not self.state_input_keys and self.pointcloud_feature is None:
            raise ValueError(
                "SODP needs at least one usable observation: 'observation.state' (S,), "
                "'observation.environment_state' (S,) or 'observation.pointcloud' (N, 3|6); camera images "
                f"are not an SODP input. Got input features: {sorted(inputs)}."
            )
        if cameras:
            used = self.state_input_keys + ([OBS_POINTCLOUD] if self.pointcloud_feature is not None else [])
            logging.getLogger(__name__).warning(
                f"SODP does not read camera images: {cameras} are ignored (the planner conditions on {used})."
            )
        for key in self.state_input_keys:
            if len(feats[key].shape) != 1:
                raise ValueError(
                    f"'{key}' must be a vector of shape (S,), got shape {tuple(feats[key].shape)}."
                )
        pc = self.pointcloud_feature
        if pc is not None and (len(pc.shape) != 2 or pc.shape[1] not in (3, 6)):
            raise ValueError(f"'{OBS_POINTCLOUD}' must have shape (N, 3) or (N, 6), got {tuple(pc.shape)}.")
        act = self.action_feature
        if act is None:
            raise ValueError("SODP needs an 'action' output feature of shape (A,).")
        if len(act.shape) != 1:
            raise ValueError(f"'action' must have shape (A,), got {tuple(act.shape)}.")

    @property
    def observation_delta_indices(self) -> list[int]:
        return list(range(1 - self.n_obs_steps, 1))

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(1 - self.n_obs_steps, 1 - self.n_obs_steps + self.horizon))

    @property
    def reward_delta_indices(self) -> None:
        return None
