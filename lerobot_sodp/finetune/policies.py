"""The one place the fine-tuner tells policy types apart.

`--policy.path`'s `type` picks a `PolicyKind` (`sodp`: our planner; `diffusion`: LeRobot's DiffusionPolicy),
which checks the config, loads the policy and returns a `FinetunePolicy`: the LeRobot policy (saved and
evaluated as it is), the `Denoiser` whose chain is fine-tuned, the chain's sampler, the observation keys and
how the inference weights follow the trained ones. The loop works on that record and never asks the type.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from lerobot.configs import FeatureType, PolicyFeature
from torch import nn

from lerobot_sodp.compat import check_planner_fits_env
from lerobot_sodp.constants import ACTION, OBS_ENV_STATE, OBS_STATE
from lerobot_sodp.finetune.chain import ChainSampler

# DPPO's stochastic sampler, for a policy whose config has no chain settings of its own
DEFAULT_CHAIN_ETA = 1.0
DEFAULT_CHAIN_MIN_STD = 0.1


@dataclass(eq=False)
class FinetunePolicy:
    policy: nn.Module  # the LeRobot policy: saved with save_pretrained, evaluated as lerobot-eval runs it
    denoiser: nn.Module  # the fine-tuned `finetune.chain.Denoiser`; its parameters are the policy's
    sampler: ChainSampler
    observation_keys: list[str]  # the normalised observation windows the denoiser reads
    critic_keys: list[str]  # the vector observations the GAE critic reads
    sync_inference_weights: Callable[[], None]  # after an update: the weights inference uses follow


class PolicyKind(abc.ABC):
    """How the fine-tuner checks, loads and drives one policy type."""

    min_std_flag = "--finetune.chain_min_std"  # where the policy's own std floor is set

    @abc.abstractmethod
    def own_chain(self, policy_cfg) -> tuple[float | None, float | None]:
        """The policy config's own (chain eta, min std); None where it has none."""

    @abc.abstractmethod
    def features(self, policy_cfg) -> dict[str, PolicyFeature]:
        """The observations the denoiser reads and the action it writes."""

    @abc.abstractmethod
    def load(self, cfg, load_from: Path, resumed: bool, device: torch.device) -> FinetunePolicy:
        """The policy at `load_from` (a pre-trained checkpoint, or the run's last when `resumed`)."""

    def chain_settings(self, policy_cfg, ft) -> tuple[float, float]:
        """(eta, min std) of the fine-tuned chain: --finetune.chain_eta / chain_min_std, else the policy's
        own, else DPPO's."""
        own_eta, own_min_std = self.own_chain(policy_cfg)
        eta = ft.chain_eta if ft.chain_eta is not None else own_eta
        min_std = ft.chain_min_std if ft.chain_min_std is not None else own_min_std
        return (
            DEFAULT_CHAIN_ETA if eta is None else eta,
            DEFAULT_CHAIN_MIN_STD if min_std is None else min_std,
        )

    def sampler(self, cfg) -> ChainSampler:
        eta, min_std = self.chain_settings(cfg.policy, cfg.finetune)
        start = cfg.policy.n_obs_steps - 1  # both policies' chunks start at the oldest observation
        executed = slice(start, start + cfg.policy.n_action_steps)
        return ChainSampler(cfg.chain_steps, eta, min_std, executed)

    def validate(self, cfg) -> None:
        """Refuse a policy this chain cannot fine-tune, naming the flag."""
        _, min_std = self.chain_settings(cfg.policy, cfg.finetune)
        if min_std <= 0:
            flag = "--finetune.chain_min_std" if cfg.finetune.chain_min_std is not None else self.min_std_flag
            raise ValueError(
                f"{flag} (the sampler's per-denoising-step std floor in fine-tuning) must be > 0: PPO needs "
                f"the log-prob of the last step, whose DDIM variance is 0; got {min_std}."
            )
        planner = f"--policy.path={cfg.policy.pretrained_path}"
        check_planner_fits_env(cfg.policy, cfg.env, planner, wanted=self.features(cfg.policy))


class SODPKind(PolicyKind):
    min_std_flag = "--policy.chain_min_std"

    def own_chain(self, policy_cfg) -> tuple[float | None, float | None]:
        return policy_cfg.chain_eta, policy_cfg.chain_min_std

    def features(self, policy_cfg) -> dict[str, PolicyFeature]:
        from lerobot_sodp.compat import planner_features

        return planner_features(policy_cfg)

    def load(self, cfg, load_from: Path, resumed: bool, device: torch.device) -> FinetunePolicy:
        from lerobot_sodp.modeling_sodp import SODPPolicy

        policy = SODPPolicy.from_pretrained(load_from, config=cfg.policy).to(device)
        if not resumed:
            policy.load_ema_into_model()  # fine-tune the weights the checkpoint is evaluated with
        policy.copy_weights_to_ema()
        return FinetunePolicy(
            policy=policy,
            denoiser=policy.model,
            sampler=self.sampler(cfg),
            observation_keys=policy.observation_keys,
            critic_keys=list(policy.config.state_input_keys),
            sync_inference_weights=policy.copy_weights_to_ema,
        )


class DiffusionKind(PolicyKind):
    """LeRobot's DiffusionPolicy: no EMA copy (inference runs the trained weights), inputs
    observation.state and observation.environment_state (images are refused)."""

    def own_chain(self, policy_cfg) -> tuple[float | None, float | None]:
        return None, None

    def features(self, policy_cfg) -> dict[str, PolicyFeature]:
        inputs = policy_cfg.input_features or {}
        keys = [k for k in (OBS_STATE, OBS_ENV_STATE) if k in inputs]
        return {**{k: inputs[k] for k in keys}, ACTION: policy_cfg.action_feature}

    def validate(self, cfg) -> None:
        inputs = cfg.policy.input_features or {}
        cameras = sorted(k for k, f in inputs.items() if f.type is FeatureType.VISUAL)
        if cameras:
            raise ValueError(
                f"--policy.path={cfg.policy.pretrained_path} reads camera images {cameras}: "
                "lerobot-sodp-finetune fine-tunes state-based DiffusionPolicies (observation.state and "
                "observation.environment_state)."
            )
        super().validate(cfg)

    def load(self, cfg, load_from: Path, resumed: bool, device: torch.device) -> FinetunePolicy:
        from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

        from lerobot_sodp.finetune.lerobot_diffusion import DiffusionDenoiser

        policy = DiffusionPolicy.from_pretrained(load_from, config=cfg.policy).to(device)
        keys = [k for k in self.features(cfg.policy) if k != ACTION]
        return FinetunePolicy(
            policy=policy,
            denoiser=DiffusionDenoiser(policy.diffusion, cfg.chain_steps),
            sampler=self.sampler(cfg),
            observation_keys=keys,
            critic_keys=keys,
            sync_inference_weights=lambda: None,
        )


KINDS: dict[str, PolicyKind] = {"sodp": SODPKind(), "diffusion": DiffusionKind()}


def policy_kind(policy_cfg) -> PolicyKind:
    kind = KINDS.get(policy_cfg.type)
    if kind is None:
        raise ValueError(
            f"lerobot-sodp-finetune fine-tunes {' and '.join(KINDS)} policies; --policy.path is "
            f"'{policy_cfg.type}'."
        )
    return kind
