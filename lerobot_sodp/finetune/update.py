"""The update phase: PPO over the rollout's (chunk, fine-tuned denoising step) pairs, the regulariser, and
the critic's fit, as gradient steps over explicit state (docs/method.md §3).

Each minibatch of pairs is evaluated in one denoiser call; the critic is fitted on as many chunk minibatches
beside them. With `reg_timing=after` the regulariser takes its steps (as many as the PPO phase took) after
the PPO epochs, alone. `target_kl` ends the PPO epochs at the first minibatch beyond it.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor, nn

from lerobot_sodp.finetune import objectives as obj
from lerobot_sodp.finetune.buffers import TaskTargetBuffers
from lerobot_sodp.finetune.chain import FineTunedChain
from lerobot_sodp.finetune.config import FinetuneConfig
from lerobot_sodp.finetune.distributed import Processes
from lerobot_sodp.finetune.storage import PairBatch, RolloutPairs, RolloutStorage

logger = logging.getLogger(__name__)


@dataclass(eq=False)
class Learner:
    """What the gradient steps move and how: the planner's and the critic's parameters with their own
    optimizers, the PPO objective's constants per fine-tuned denoising step, and the processes whose
    gradients are averaged."""

    procs: Processes
    device: torch.device
    planner_params: list[nn.Parameter]
    critic: obj.StateCritic | None
    critic_params: list[nn.Parameter]
    critic_keys: list[str]  # the observation windows the critic reads
    optimizers: dict[str, torch.optim.Optimizer]  # "planner", and "critic" with one
    clip_eps: Tensor  # (K',) PPO clip range per fine-tuned denoising step
    step_weights: Tensor  # (K',) advantage weight per fine-tuned denoising step
    log_prob_scale: float  # on the log-ratio: 1 / dims for the per-dimension mean


@dataclass(frozen=True)
class RegulariserData:
    """The regulariser's own chunks: the target buffer (bc) or the pre-training batches (pretrain)."""

    target: TaskTargetBuffers | None
    batch_size: int  # chunks per bc batch (pretrain's batches come in their own size)
    pretrain_batches: Iterator | None


@dataclass
class UpdateTally:
    """What the update phase logs: per-step values averaged at the end, and counts."""

    values: dict[str, list[float]] = field(default_factory=dict)
    updates: int = 0
    skipped: int = 0
    reg_updates: int = 0
    kl_stop: int = 0

    def add(self, key: str, value: float) -> None:
        self.values.setdefault(key, []).append(value)


def regulariser_loss(
    reg: str, chain: FineTunedChain, data: RegulariserData, batch: PairBatch | None, device: torch.device
) -> Tensor | None:
    """The `reg` regulariser's loss on this minibatch, or None when it has nothing to act on (reg=none; an
    empty target buffer). bc and pretrain draw chunks of their own data; kl acts on the minibatch's pairs."""
    model = chain.model
    if reg == "bc":
        if len(data.target) == 0:
            return None
        t_obs, t_chunks = data.target.sample(data.batch_size)
        t_obs = {k: v.to(device) for k, v in t_obs.items()}
        with chain.autocast():
            return obj.bc_loss(model, t_obs, t_chunks.to(device))
    if reg == "kl":
        step = batch.step.to(device)
        return obj.pair_kl_to_reference(
            model, chain.frozen, batch.obs, batch.x_t, chain.step_t[step], chain.step_t_prev[step],
            autocast=chain.autocast(), eta=chain.sampler.eta, min_std=chain.sampler.min_std,
        )  # fmt: skip
    if reg == "pretrain":
        p_obs, p_actions = next(data.pretrain_batches)
        with chain.autocast():
            return obj.bc_loss(model, p_obs, p_actions)
    return None


def apply_gradients(
    learner: Learner, planner_loss: Tensor | None, critic_loss: Tensor | None, max_grad_norm: float
) -> dict | None:
    """Backward, average over processes, clip planner and critic apart, step the optimizers whose loss is
    given. A non-finite loss or gradient skips the step on every process (returns None)."""
    total = sum(x for x in (planner_loss, critic_loss) if x is not None)
    if not learner.procs.all_finite(total):
        logger.warning(f"non-finite loss ({total.item()}): update skipped")
        return None
    for opt in learner.optimizers.values():
        opt.zero_grad(set_to_none=True)
    total.backward()
    norms = {}
    for name, params, loss in (
        ("planner", learner.planner_params, planner_loss),
        ("critic", learner.critic_params, critic_loss),
    ):
        if loss is None:
            continue
        learner.procs.average_gradients(params)
        norms[name] = torch.nn.utils.clip_grad_norm_(params, max_grad_norm)
    if not all(torch.isfinite(n) for n in norms.values()):
        logger.warning("non-finite gradient: update skipped")
        return None
    for name in norms:
        learner.optimizers[name].step()
    return {f"{name}_grad_norm": float(n) for name, n in norms.items()}


def _ppo_term(
    ft: FinetuneConfig, chain: FineTunedChain, learner: Learner, tally: UpdateTally, batch: PairBatch,
    advantages: Tensor,
) -> Tensor | None:  # fmt: skip
    """The PPO loss of a pair minibatch (its statistics into `tally`); None when target_kl stops here."""
    k = batch.step.to(learner.device)
    new_log_probs = chain.pair_log_probs(batch.obs, batch.x_t, batch.x_next, batch.step)
    loss, stats = obj.ppo_loss(
        new_log_probs,
        batch.old_log_probs,
        advantages[batch.chunk].to(learner.device) * learner.step_weights[k],
        learner.clip_eps[k],
        log_prob_scale=learner.log_prob_scale,
    )
    for key, value in stats.items():
        tally.add(key, value)
    if ft.target_kl is not None and learner.procs.mean(stats["approx_kl"]) > ft.target_kl:
        tally.kl_stop = 1
        return None
    return loss


def gradient_step(
    ft: FinetuneConfig,
    chain: FineTunedChain,
    learner: Learner,
    reg_data: RegulariserData,
    tally: UpdateTally,
    batch: PairBatch | None,
    advantages: Tensor,
    critic_batch: tuple[dict[str, Tensor], Tensor] | None,
    *,
    ppo: bool,
    reg: bool,
) -> bool:
    """One gradient step on a pair minibatch (PPO and/or the regulariser, weighted by reg_weight) and a
    chunk minibatch (the critic: observations and returns). False when target_kl stops the update here (no
    step taken)."""
    terms: dict[str, Tensor] = {}
    if ppo:
        terms["ppo"] = _ppo_term(ft, chain, learner, tally, batch, advantages)
        if terms["ppo"] is None:
            return False
    if reg:
        reg_loss = regulariser_loss(ft.reg, chain, reg_data, batch, learner.device)
        if reg_loss is not None:
            terms["reg"] = reg_loss
    planner_loss = None
    if "ppo" in terms or "reg" in terms:
        planner_loss = terms.get("ppo", 0.0) + ft.reg_weight * terms.get("reg", 0.0)
    critic_loss = None
    if critic_batch is not None:
        c_obs, c_returns = critic_batch
        terms["value"] = critic_loss = obj.value_loss(learner.critic, c_obs, c_returns, learner.critic_keys)
    if planner_loss is None and critic_loss is None:
        return True
    applied = apply_gradients(learner, planner_loss, critic_loss, ft.max_grad_norm)
    if applied is None:
        tally.skipped += 1
        return True
    tally.updates += 1
    tally.reg_updates += int("reg" in terms)
    for key, value in applied.items():
        tally.add(key, value)
    if planner_loss is not None:
        tally.add("loss_total", float(planner_loss.detach()))
    for key, value in terms.items():
        tally.add(f"loss_{key}", value.item())
    return True


def update(
    ft: FinetuneConfig,
    chain: FineTunedChain,
    learner: Learner,
    reg_data: RegulariserData,
    storage: RolloutStorage,
    advantages: Tensor,
    returns: Tensor | None = None,
    train_planner: bool = True,
) -> tuple[dict[str, float], int]:
    """update_epochs passes over the rollout's pairs in minibatches. `train_planner=False` (seeding, critic
    warm-up) fits the critic only. Returns the metrics row's part and how many steps a non-finite loss or
    gradient skipped."""
    pairs = RolloutPairs(storage, chain.ft_indices)
    adv = advantages.flatten()
    ret = returns.flatten() if returns is not None else None
    joint = ft.reg_timing == "joint" or not ft.uses_ppo
    with_ppo, with_reg = train_planner and ft.uses_ppo, train_planner and joint
    tally = UpdateTally()

    def step(batch: PairBatch | None, fit, ppo: bool, reg: bool) -> bool:
        return gradient_step(ft, chain, learner, reg_data, tally, batch, adv, fit, ppo=ppo, reg=reg)

    minibatches = _epochs(ft, learner, pairs, ret, step, with_ppo, with_reg)
    if train_planner and not joint:
        for _ in range(minibatches):
            index = torch.randint(0, len(pairs), (min(ft.minibatch_size, len(pairs)),))
            batch = pairs.gather(index, learner.device) if ft.reg == "kl" else None
            step(batch, None, False, True)
    return _summary(tally, train_planner), tally.skipped


def _epochs(ft: FinetuneConfig, learner: Learner, pairs: RolloutPairs, ret: Tensor | None, step,
            with_ppo: bool, with_reg: bool) -> int:  # fmt: skip
    """The update_epochs passes over shuffled pair minibatches, each beside a critic chunk minibatch;
    returns the minibatch steps taken (until target_kl stops them)."""
    n_minibatches = max(1, math.ceil(len(pairs) / ft.minibatch_size))
    needs_pairs = with_ppo or (with_reg and ft.reg == "kl")
    device = learner.device

    def critic_batch(chunks: Tensor) -> tuple[dict[str, Tensor], Tensor]:
        obs = {key: pairs.obs[key][chunks].to(device) for key in learner.critic_keys}
        return obs, ret[chunks].to(device)

    minibatches = 0
    for _epoch in range(ft.update_epochs):
        pair_batches = torch.randperm(len(pairs)).tensor_split(n_minibatches)
        # The critic's chunk minibatches, one beside each pair minibatch (reused when there are fewer).
        chunk_batches = (
            torch.randperm(pairs.n_chunks).tensor_split(min(n_minibatches, pairs.n_chunks))
            if learner.critic is not None
            else None
        )
        for i, index in enumerate(pair_batches):
            batch = pairs.gather(index, device) if needs_pairs else None
            fit = critic_batch(chunk_batches[i % len(chunk_batches)]) if chunk_batches is not None else None
            if not step(batch, fit, with_ppo, with_reg):
                return minibatches
            minibatches += 1
    return minibatches


def _summary(tally: UpdateTally, train_planner: bool) -> dict[str, float]:
    out = {k: float(np.mean(v)) for k, v in tally.values.items()}
    if "ratio_min" in tally.values:
        out["ratio_min"] = float(np.min(tally.values["ratio_min"]))
        out["ratio_max"] = float(np.max(tally.values["ratio_max"]))
    out.update(
        updates=tally.updates,
        reg_updates=tally.reg_updates,
        kl_stop=tally.kl_stop,
        critic_warmup=int(not train_planner),
    )
    return out
