"""SODPPolicy (LeRobot's contract: queues, select_action, forward, EMA) around SODPPlanner, the plain
`nn.Module` that owns the model: observation encoders, denoiser, noise schedule, the loss and sampling.

As in LeRobot's Diffusion Policy (`DiffusionPolicy` around `DiffusionModel`), the policy stays thin; the RL
fine-tuner takes the planner itself (its denoising-chain API: `sample_chain`, `chain_log_probs`), which
shares every formula with inference through `lerobot_sodp.diffusion`.

No `from __future__ import annotations` here: LeRobot's policy contract test reads the `config` annotation of
`SODPPolicy.__init__` with `inspect.signature` and `issubclass`, which needs the class, not a string.
"""

import copy
from collections import deque
from pathlib import Path

import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.utils import populate_queues
from torch import Tensor, nn

from lerobot_sodp import diffusion
from lerobot_sodp.compat import describe, feature_mismatches, planner_features
from lerobot_sodp.config_loading import private_tempdir, stored_config
from lerobot_sodp.configuration_sodp import SODPConfig
from lerobot_sodp.constants import ACTION, OBS_POINTCLOUD
from lerobot_sodp.diffusion import ChainSample, NoiseSchedule
from lerobot_sodp.nets.encoders import PointCloudEncoder, StateEncoder
from lerobot_sodp.nets.mlp_denoiser import MLPDenoiser
from lerobot_sodp.nets.unet1d import ConditionalUnet1D


class SODPPlanner(nn.Module):
    """p(a^0 | s): a conditional diffusion model over action chunks, built from an SODPConfig alone.

    `encode(batch)` turns the last T_o observations into the global condition; `eps(a_k, t, cond)` predicts
    the noise; `loss` is L_pre (and L_BC); `sample` is inference; `sample_chain` / `chain_log_probs` are the
    stochastic sampler's chain and its per-step log-probs, for RL fine-tuning.
    """

    def __init__(self, config: SODPConfig):
        super().__init__()
        self.config = config
        feats = config.input_features
        self.state_keys = list(config.state_input_keys)
        # One encoder per vector input, keyed by position (module names cannot hold dots).
        self.state_encoders = nn.ModuleList(
            [StateEncoder(feats[k].shape[0], tuple(config.state_encoder_dims)) for k in self.state_keys]
        )
        pc = config.pointcloud_feature
        self.pointcloud_encoder = None
        if pc is not None:
            pc_dim = pc.shape[1] if config.pointcloud_use_rgb else 3
            self.pointcloud_encoder = PointCloudEncoder(
                pc_dim, tuple(config.pointcloud_encoder_dims), config.pointcloud_out_dim
            )
        per_step = sum(e.out_dim for e in self.state_encoders)
        per_step += self.pointcloud_encoder.out_dim if self.pointcloud_encoder is not None else 0
        self.cond_dim = per_step * config.n_obs_steps
        action_dim = config.action_feature.shape[0]
        if config.denoiser == "unet":
            self.denoiser = ConditionalUnet1D(
                action_dim, self.cond_dim, tuple(config.down_dims), config.kernel_size, config.n_groups,
                config.diffusion_step_embed_dim, config.use_film_scale_modulation,
            )  # fmt: skip
        else:
            self.denoiser = MLPDenoiser(
                action_dim, config.horizon, self.cond_dim, config.mlp_hidden_dim, config.mlp_n_layers,
                config.diffusion_step_embed_dim,
            )  # fmt: skip
        self.schedule = NoiseSchedule.from_config(config)

    def __deepcopy__(self, memo: dict) -> "SODPPlanner":
        """Copies (EMA, the fine-tuner's frozen planner) share the config object: one source of settings."""
        memo[id(self.config)] = self.config
        new = self.__class__.__new__(self.__class__)
        memo[id(self)] = new
        for key, value in self.__dict__.items():
            new.__dict__[key] = copy.deepcopy(value, memo)
        return new

    @property
    def chunk_shape(self) -> tuple[int, int]:
        return self.config.horizon, self.config.action_feature.shape[0]

    # ---- The network
    def encode(self, batch: dict[str, Tensor]) -> Tensor:
        """Normalised observation windows (B, T_o, ...) -> global condition (B, T_o * per-step features)."""
        t_o = self.config.n_obs_steps
        parts = []
        for key, encoder in zip(self.state_keys, self.state_encoders, strict=True):
            x = batch[key]
            if x.ndim == 2 and t_o == 1:
                x = x.unsqueeze(1)
            if x.ndim != 3 or x.shape[1] != t_o:
                raise ValueError(f"'{key}' must be (B, n_obs_steps={t_o}, S), got {tuple(x.shape)}")
            parts.append(encoder(x))
        if self.pointcloud_encoder is not None:
            points = batch[OBS_POINTCLOUD]
            if points.ndim == 3 and t_o == 1:
                points = points.unsqueeze(1)
            if points.ndim != 4 or points.shape[1] != t_o:
                raise ValueError(
                    f"'{OBS_POINTCLOUD}' must be (B, n_obs_steps={t_o}, N, D), got {tuple(points.shape)}"
                )
            if not self.config.pointcloud_use_rgb:
                points = points[..., :3]
            b, t = points.shape[:2]
            parts.append(self.pointcloud_encoder(points.flatten(0, 1)).view(b, t, -1))
        return torch.cat(parts, dim=-1).flatten(1)

    def eps(self, sample: Tensor, t: int, cond: Tensor) -> Tensor:
        """Per-step denoiser call for the sampler: one timestep for the whole batch."""
        timesteps = torch.full((sample.shape[0],), t, device=sample.device, dtype=torch.long)
        return self.denoiser(sample, timesteps, cond)

    def eps_batched(self, sample: Tensor, t: Tensor, cond: Tensor) -> Tensor:
        """Denoiser call with one timestep per sample (the loss)."""
        return self.denoiser(sample, t, cond)

    # ---- Loss and sampling
    def loss(self, batch: dict[str, Tensor], actions: Tensor) -> Tensor:
        """L_pre (= L_BC on the fine-tuner's target buffer): epsilon-prediction DDPM loss over the chunks."""
        if actions.ndim != 3 or actions.shape[1] != self.config.horizon:
            raise ValueError(
                f"'{ACTION}' batch must be (B, horizon={self.config.horizon}, A), got {tuple(actions.shape)}"
            )
        return diffusion.diffusion_loss(self.eps_batched, actions, self.encode(batch), self.schedule).mean()

    def sample(self, cond: Tensor, noise: Tensor | None = None) -> Tensor:
        """Inference: DDIM with --policy.ddim_eta (0: deterministic given the initial noise) -> (B, H, A)."""
        cfg = self.config
        out = diffusion.sample(
            self.eps, cond, self.schedule, shape=self.chunk_shape, num_steps=cfg.num_inference_steps,
            eta=cfg.ddim_eta, noise=noise,
        )  # fmt: skip
        return out.actions

    def sample_chain(
        self,
        cond: Tensor,
        generator: torch.Generator | None = None,
        log_prob_mask: Tensor | None = None,
        noise_clip: float | None = None,
        log_prob_clamp: tuple[float | None, float | None] | None = None,
    ) -> ChainSample:
        """The stochastic sampler (chain_eta, std floor chain_min_std): the chain a^K..a^0 and per-step
        log-probs (over the dims `log_prob_mask` keeps, all by default; `diffusion.sample` for the guards)."""
        cfg = self.config
        return diffusion.sample(
            self.eps, cond, self.schedule, shape=self.chunk_shape, num_steps=cfg.num_inference_steps,
            eta=cfg.chain_eta, min_std=cfg.chain_min_std, generator=generator, record_chain=True,
            log_prob_mask=log_prob_mask, noise_clip=noise_clip, log_prob_clamp=log_prob_clamp,
        )  # fmt: skip

    def chain_log_probs(
        self,
        cond: Tensor,
        chain: Tensor,
        step_indices: list[int] | None = None,
        log_prob_mask: Tensor | None = None,
        log_prob_clamp: tuple[float | None, float | None] | None = None,
    ) -> Tensor:
        """Per-step log-probs (B, S) of a stored chain under the current weights."""
        cfg = self.config
        return diffusion.chain_log_probs(
            self.eps, cond, chain, self.schedule, num_steps=cfg.num_inference_steps, eta=cfg.chain_eta,
            min_std=cfg.chain_min_std, step_indices=step_indices, log_prob_mask=log_prob_mask,
            log_prob_clamp=log_prob_clamp,
        )  # fmt: skip

    def pair_log_probs(
        self,
        cond: Tensor,
        x_t: Tensor,
        x_next: Tensor,
        t: Tensor,
        t_prev: Tensor,
        log_prob_mask: Tensor | None = None,
        log_prob_clamp: tuple[float | None, float | None] | None = None,
    ) -> Tensor:
        """log-probs (B,) of B (state, denoising step) pairs, each at its own step, in one denoiser call."""
        cfg = self.config
        return diffusion.pair_log_probs(
            self.eps_batched, cond, x_t, x_next, t, t_prev, self.schedule, eta=cfg.chain_eta,
            min_std=cfg.chain_min_std, log_prob_mask=log_prob_mask, log_prob_clamp=log_prob_clamp,
        )  # fmt: skip


class SODPPolicy(PreTrainedPolicy):
    config_class = SODPConfig
    name = "sodp"

    def __init__(self, config: SODPConfig, **kwargs):
        super().__init__(config)
        config.validate_features()
        self.config = config
        self.model = SODPPlanner(config)
        self.ema_model = None
        if config.use_ema:
            self.ema_model = copy.deepcopy(self.model).requires_grad_(False)
        # Number of EMA updates so far; a buffer so that it survives save/load and resume.
        self.register_buffer("ema_updates", torch.zeros((), dtype=torch.long))
        self._queues: dict[str, deque] = {}
        self.reset()

    # ---- LeRobot contract -------------------------------------------------------------------------------

    @property
    def observation_keys(self) -> list[str]:
        keys = list(self.config.state_input_keys)
        if self.config.pointcloud_feature is not None:
            keys.append(OBS_POINTCLOUD)
        return keys

    @classmethod
    def from_pretrained(
        cls, pretrained_name_or_path: str | Path, *, config: SODPConfig | None = None, **kwargs
    ) -> "SODPPolicy":
        """LeRobot's loader, after checking that `config` (lerobot-eval puts the env's action into it) has
        the features the checkpoint (a folder or a Hub id) was trained with: a mismatch is named here, not
        as a weight-size error."""
        saved = stored_config(pretrained_name_or_path, **kwargs) if config is not None else None
        if saved is not None:
            trained = {**saved.get("input_features", {}), **saved.get("output_features", {})}
            wanted = {k: v for k, v in trained.items() if k in planner_features(config)}
            given = {**(config.input_features or {}), **(config.output_features or {})}
            problems = feature_mismatches(wanted, given)
            if problems:
                raise ValueError(
                    f"The planner at {pretrained_name_or_path} was trained on {describe(wanted)}, but is "
                    f"asked to run with {describe(given)} (in lerobot-eval: the env's features): "
                    + "; ".join(problems)
                    + ". Evaluate it on the env and task it was pre-trained for."
                )
        with private_tempdir():  # LeRobot's config loading (config=None) leaves a temp file otherwise
            return super().from_pretrained(pretrained_name_or_path, config=config, **kwargs)

    def _check_observation(self, batch: dict[str, Tensor]) -> None:
        """The env's observation has every input of the planner in its shape (B, *shape), else a clear error
        naming the key and both shapes (instead of a tensor-size error inside the encoder)."""
        for key in self.observation_keys:
            expected = tuple(self.config.input_features[key].shape)
            if key not in batch:
                raise KeyError(
                    f"The observation has no '{key}' {expected}, an input of this planner; it has "
                    f"{sorted(batch)}. Run the planner on an env with the observations it was trained on."
                )
            got = tuple(batch[key].shape[1:])
            if got != expected:
                raise ValueError(
                    f"The observation's '{key}' has shape {got} per env; this planner was trained on "
                    f"{expected}. Run it on the env and task it was pre-trained for."
                )

    def get_optim_params(self):
        return self.model.parameters()

    def reset(self) -> None:
        """Clear observation and action queues; call on env.reset()."""
        self._queues = {k: deque(maxlen=self.config.n_obs_steps) for k in self.observation_keys}
        self._queues[ACTION] = deque(maxlen=self.config.n_action_steps)

    @property
    def inference_net(self) -> SODPPlanner:
        """EMA weights when enabled (as Diffusion Policy evaluates), else the trained weights."""
        return self.ema_model if self.ema_model is not None else self.model

    @torch.no_grad()
    def update(self) -> None:
        """EMA step; lerobot-train calls `policy.update()` after every optimizer step."""
        if self.ema_model is None:
            return
        step = int(self.ema_updates.item())
        decay = min(self.config.ema_decay, 1.0 - (1.0 + step) ** -self.config.ema_power)
        for ema_p, p in zip(self.ema_model.parameters(), self.model.parameters()):
            ema_p.lerp_(p.detach(), 1.0 - decay)
        for ema_b, b in zip(self.ema_model.buffers(), self.model.buffers()):
            ema_b.copy_(b)
        self.ema_updates += 1

    def copy_weights_to_ema(self) -> None:
        """Make the EMA copy equal the trained weights (the fine-tuner keeps them in lockstep)."""
        if self.ema_model is not None:
            self.ema_model.load_state_dict(self.model.state_dict())

    def load_ema_into_model(self) -> None:
        """Start training from the EMA weights (what a pre-trained checkpoint is evaluated with)."""
        if self.ema_model is not None:
            self.model.load_state_dict(self.ema_model.state_dict())

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        """L_pre: epsilon-prediction DDPM loss over the action chunk given the last T_o observations."""
        loss = self.model.loss(batch, batch[ACTION])
        return loss, {"loss": loss.item()}

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """The `n_action_steps` actions to execute (B, n_action_steps, A), in normalised units.

        With populated queues (online) the observation window comes from them; otherwise `batch` must hold
        (B, T_o, ...) windows (offline).
        """
        if any(len(self._queues[k]) > 0 for k in self.observation_keys):
            batch = {k: torch.stack(list(self._queues[k]), dim=1) for k in self.observation_keys}
        net = self.inference_net
        return net.sample(net.encode(batch), noise=noise)[:, self.config.executed_slice]

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """One action per call (B, A); a new chunk is planned every `n_action_steps` calls."""
        self._check_observation(batch)
        batch = {k: v for k, v in batch.items() if k in self.observation_keys}
        self._queues = populate_queues(self._queues, batch)
        if len(self._queues[ACTION]) == 0:
            actions = self.predict_action_chunk(batch, noise=noise)
            self._queues[ACTION].extend(actions.transpose(0, 1))
        return self._queues[ACTION].popleft()
