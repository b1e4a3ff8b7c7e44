"""SODPPolicy: LeRobot's contract (queues, select_action, forward, EMA) around the plain planner network.

The denoising-chain API (`sample_chain`, `chain_log_probs`) is what the RL fine-tuner uses; it shares every
formula with inference through `lerobot_sodp.diffusion`.
"""

from __future__ import annotations

import copy
from collections import deque

import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.utils import populate_queues
from torch import Tensor

from lerobot_sodp import diffusion
from lerobot_sodp.configuration_sodp import SODPConfig
from lerobot_sodp.constants import ACTION, OBS_POINTCLOUD
from lerobot_sodp.diffusion import ChainSample, NoiseSchedule
from lerobot_sodp.nets.planner import SODPNetwork


def build_network(config: SODPConfig) -> SODPNetwork:
    feats = config.input_features
    pc = config.pointcloud_feature
    pc_dim = None
    if pc is not None:
        pc_dim = pc.shape[1] if config.pointcloud_use_rgb else 3
    return SODPNetwork(
        state_dims={k: feats[k].shape[0] for k in config.state_input_keys},
        action_dim=config.action_feature.shape[0],
        horizon=config.horizon,
        n_obs_steps=config.n_obs_steps,
        pointcloud_dim=pc_dim,
        denoiser=config.denoiser,
        state_encoder_dims=tuple(config.state_encoder_dims),
        pointcloud_encoder_dims=tuple(config.pointcloud_encoder_dims),
        pointcloud_out_dim=config.pointcloud_out_dim,
        down_dims=tuple(config.down_dims),
        kernel_size=config.kernel_size,
        n_groups=config.n_groups,
        time_embed_dim=config.diffusion_step_embed_dim,
        film_scale=config.use_film_scale_modulation,
        mlp_hidden_dim=config.mlp_hidden_dim,
        mlp_n_layers=config.mlp_n_layers,
    )


class SODPPolicy(PreTrainedPolicy):
    config_class = SODPConfig
    name = "sodp"

    def __init__(self, config: SODPConfig, **kwargs):
        super().__init__(config)
        config.validate_features()
        self.config = config
        self.model = build_network(config)
        self.ema_model = None
        if config.use_ema:
            self.ema_model = copy.deepcopy(self.model).requires_grad_(False)
        # Number of EMA updates so far; a buffer so that it survives save/load and resume.
        self.register_buffer("ema_updates", torch.zeros((), dtype=torch.long))
        self.schedule = NoiseSchedule.from_config(config)
        self._queues: dict[str, deque] = {}
        self.reset()

    # ---- LeRobot contract -------------------------------------------------------------------------------

    @property
    def observation_keys(self) -> list[str]:
        keys = list(self.config.state_input_keys)
        if self.config.pointcloud_feature is not None:
            keys.append(OBS_POINTCLOUD)
        return keys

    def get_optim_params(self):
        return self.model.parameters()

    def reset(self) -> None:
        """Clear observation and action queues; call on env.reset()."""
        self._queues = {k: deque(maxlen=self.config.n_obs_steps) for k in self.observation_keys}
        self._queues[ACTION] = deque(maxlen=self.config.n_action_steps)

    @property
    def inference_net(self) -> SODPNetwork:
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
        actions = batch[ACTION]
        if actions.ndim != 3 or actions.shape[1] != self.config.horizon:
            raise ValueError(
                f"'{ACTION}' batch must be (B, horizon={self.config.horizon}, A), got {tuple(actions.shape)}"
            )
        cond = self.encode_observations(batch, self.model)
        loss = diffusion.diffusion_loss(self.model.eps_batched, actions, cond, self.schedule).mean()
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
        cond = self.encode_observations(batch, net)
        result = diffusion.sample(
            net.eps,
            cond,
            self.schedule,
            shape=(self.config.horizon, self.config.action_feature.shape[0]),
            num_steps=self.config.num_inference_steps,
            eta=self.config.ddim_eta,
            noise=noise,
        )
        return result.actions[:, self.config.executed_slice]

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """One action per call (B, A); a new chunk is planned every `n_action_steps` calls."""
        batch = {k: v for k, v in batch.items() if k in self.observation_keys}
        self._queues = populate_queues(self._queues, batch)
        if len(self._queues[ACTION]) == 0:
            actions = self.predict_action_chunk(batch, noise=noise)
            self._queues[ACTION].extend(actions.transpose(0, 1))
        return self._queues[ACTION].popleft()

    # ---- Observation encoding and the denoising-chain API -----------------------------------------------

    def encode_observations(self, batch: dict[str, Tensor], net: SODPNetwork) -> Tensor:
        """Normalised observation windows (B, T_o, ...) -> global condition (B, C)."""
        t_o = self.config.n_obs_steps
        states = {}
        for key in self.config.state_input_keys:
            x = batch[key]
            if x.ndim == 2 and t_o == 1:
                x = x.unsqueeze(1)
            if x.ndim != 3 or x.shape[1] != t_o:
                raise ValueError(f"'{key}' must be (B, n_obs_steps={t_o}, S), got {tuple(x.shape)}")
            states[key] = x
        points = None
        if self.config.pointcloud_feature is not None:
            points = batch[OBS_POINTCLOUD]
            if points.ndim == 3 and t_o == 1:
                points = points.unsqueeze(1)
            if points.ndim != 4 or points.shape[1] != t_o:
                raise ValueError(
                    f"'{OBS_POINTCLOUD}' must be (B, n_obs_steps={t_o}, N, D), got {tuple(points.shape)}"
                )
            if not self.config.pointcloud_use_rgb:
                points = points[..., :3]
        return net.encode(states, points)

    def sample_chain(
        self,
        cond: Tensor,
        net: SODPNetwork | None = None,
        generator: torch.Generator | None = None,
        log_prob_mask: Tensor | None = None,
    ) -> ChainSample:
        """Sample chunks with the stochastic sampler, returning the chain a^K..a^0 and per-step log-probs
        (over the dims `log_prob_mask` keeps, all by default)."""
        net = net if net is not None else self.model
        return diffusion.sample(
            net.eps,
            cond,
            self.schedule,
            shape=(self.config.horizon, self.config.action_feature.shape[0]),
            num_steps=self.config.num_inference_steps,
            eta=self.config.chain_eta,
            min_std=self.config.chain_min_std,
            generator=generator,
            record_chain=True,
            log_prob_mask=log_prob_mask,
        )

    def chain_log_probs(
        self,
        cond: Tensor,
        chain: Tensor,
        net: SODPNetwork | None = None,
        step_indices: list[int] | None = None,
        log_prob_mask: Tensor | None = None,
    ) -> Tensor:
        """Per-step log-probs (B, S) of a stored chain under the current weights of `net`."""
        net = net if net is not None else self.model
        return diffusion.chain_log_probs(
            net.eps,
            cond,
            chain,
            self.schedule,
            num_steps=self.config.num_inference_steps,
            eta=self.config.chain_eta,
            min_std=self.config.chain_min_std,
            step_indices=step_indices,
            log_prob_mask=log_prob_mask,
        )
