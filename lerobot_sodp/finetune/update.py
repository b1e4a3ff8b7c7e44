"""The update phase: PPO over the rollout's (chunk, fine-tuned denoising step) pairs, the regulariser, and
the critic's fit, as gradient steps over explicit state (docs/method.md §3).

Each minibatch of pairs is evaluated in one denoiser call; the critic is fitted on as many chunk minibatches
beside them. With `reg_timing=after` the regulariser takes its steps (as many as the PPO phase took) after
the PPO epochs, alone. `target_kl` ends the PPO epochs at the first minibatch beyond it.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

from lerobot_sodp.finetune import objectives as obj
from lerobot_sodp.finetune.storage import PairBatch, RolloutPairs, RolloutStorage

if TYPE_CHECKING:
    from lerobot_sodp.finetune.run import FinetuneRun

logger = logging.getLogger(__name__)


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


def regulariser_loss(run: FinetuneRun, batch: PairBatch | None) -> Tensor | None:
    """The regulariser's loss on this minibatch, or None when it has nothing to act on (reg=none; an empty
    target buffer). bc and pretrain draw chunks of their own data; kl acts on the minibatch's pairs."""
    ft, chain = run.ft, run.chain
    model = chain.model
    if ft.reg == "bc":
        if len(run.target) == 0:
            return None
        t_obs, t_chunks = run.target.sample(run.reg_batch_size)
        t_obs = {k: v.to(run.device) for k, v in t_obs.items()}
        with chain.autocast():
            return obj.bc_loss(model, t_obs, t_chunks.to(run.device))
    if ft.reg == "kl":
        step = batch.step.to(run.device)
        return obj.pair_kl_to_reference(
            model, chain.frozen, batch.obs, batch.x_t, chain.step_t[step], chain.step_t_prev[step],
            autocast=chain.autocast(), eta=chain.sampler.eta, min_std=chain.sampler.min_std,
        )  # fmt: skip
    if ft.reg == "pretrain":
        p_obs, p_actions = next(run.pretrain_batches)
        with chain.autocast():
            return obj.bc_loss(model, p_obs, p_actions)
    return None


def apply_gradients(run: FinetuneRun, planner_loss: Tensor | None, critic_loss: Tensor | None) -> dict | None:
    """Backward, average over processes, clip planner and critic apart, step the optimizers whose loss is
    given. A non-finite loss or gradient skips the step on every process (returns None)."""
    total = sum(x for x in (planner_loss, critic_loss) if x is not None)
    if not run.procs.all_finite(total):
        logger.warning(f"non-finite loss ({total.item()}): update skipped")
        return None
    for opt in run.optimizers.values():
        opt.zero_grad(set_to_none=True)
    total.backward()
    norms = {}
    for name, params, loss in (
        ("planner", run.planner_params, planner_loss),
        ("critic", run.critic_params, critic_loss),
    ):
        if loss is None:
            continue
        run.procs.average_gradients(params)
        norms[name] = torch.nn.utils.clip_grad_norm_(params, run.ft.max_grad_norm)
    if not all(torch.isfinite(n) for n in norms.values()):
        logger.warning("non-finite gradient: update skipped")
        return None
    for name in norms:
        run.optimizers[name].step()
    return {f"{name}_grad_norm": float(n) for name, n in norms.items()}


def gradient_step(
    run: FinetuneRun,
    tally: UpdateTally,
    batch: PairBatch | None,
    advantages: Tensor,
    critic_batch: tuple[dict[str, Tensor], Tensor] | None,
    *,
    ppo: bool,
    reg: bool,
) -> bool:
    """One gradient step on a pair minibatch (PPO and/or the regulariser) and a chunk minibatch (the
    critic: observations and returns). False when target_kl stops the update here (no step taken)."""
    ft = run.ft
    terms: dict[str, Tensor] = {}
    if ppo:
        k = batch.step.to(run.device)
        new_log_probs = run.chain.pair_log_probs(batch.obs, batch.x_t, batch.x_next, batch.step)
        terms["ppo"], stats = obj.ppo_loss(
            new_log_probs,
            batch.old_log_probs,
            advantages[batch.chunk].to(run.device) * run.step_weights[k],
            run.clip_eps[k],
            log_prob_scale=run.log_prob_scale,
        )
        for key, value in stats.items():
            tally.add(key, value)
        if ft.target_kl is not None and run.procs.mean(stats["approx_kl"]) > ft.target_kl:
            tally.kl_stop = 1
            return False
    if reg:
        reg_loss = regulariser_loss(run, batch)
        if reg_loss is not None:
            terms["reg"] = reg_loss
    planner_loss = None
    if "ppo" in terms or "reg" in terms:
        planner_loss = terms.get("ppo", 0.0) + ft.bc_weight * terms.get("reg", 0.0)
    critic_loss = None
    if critic_batch is not None:
        c_obs, c_returns = critic_batch
        terms["value"] = critic_loss = obj.value_loss(run.critic, c_obs, c_returns, run.critic_keys)
    if planner_loss is None and critic_loss is None:
        return True
    applied = apply_gradients(run, planner_loss, critic_loss)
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
    run: FinetuneRun,
    storage: RolloutStorage,
    advantages: Tensor,
    returns: Tensor | None = None,
    train_planner: bool = True,
) -> dict[str, float]:
    """update_epochs passes over the rollout's pairs in minibatches; EMA kept equal to the weights.
    `train_planner=False` (seeding, critic warm-up) fits the critic only. Returns the metrics row's part."""
    ft = run.ft
    pairs = RolloutPairs(storage, run.chain.ft_indices)
    adv = advantages.flatten()
    ret = returns.flatten() if returns is not None else None
    n_minibatches = max(1, math.ceil(len(pairs) / ft.minibatch_size))
    joint = ft.reg_timing == "joint" or not ft.uses_ppo
    with_ppo = train_planner and ft.uses_ppo
    with_reg = train_planner and joint
    needs_pairs = with_ppo or (with_reg and ft.reg == "kl")
    tally = UpdateTally()

    def critic_batch(chunks: Tensor) -> tuple[dict[str, Tensor], Tensor]:
        obs = {key: pairs.obs[key][chunks].to(run.device) for key in run.critic_keys}
        return obs, ret[chunks].to(run.device)

    minibatches = 0
    for _epoch in range(ft.update_epochs):
        pair_batches = torch.randperm(len(pairs)).tensor_split(n_minibatches)
        # The critic's chunk minibatches, one beside each pair minibatch (reused when there are fewer).
        chunk_batches = (
            torch.randperm(pairs.n_chunks).tensor_split(min(n_minibatches, pairs.n_chunks))
            if run.critic is not None
            else None
        )
        stopped = False
        for i, index in enumerate(pair_batches):
            batch = pairs.gather(index, run.device) if needs_pairs else None
            fit = critic_batch(chunk_batches[i % len(chunk_batches)]) if chunk_batches is not None else None
            if not gradient_step(run, tally, batch, adv, fit, ppo=with_ppo, reg=with_reg):
                stopped = True
                break
            minibatches += 1
        if stopped:
            break
    if train_planner and not joint:
        for _ in range(minibatches):
            index = torch.randint(0, len(pairs), (min(ft.minibatch_size, len(pairs)),))
            batch = pairs.gather(index, run.device) if ft.reg == "kl" else None
            gradient_step(run, tally, batch, adv, None, ppo=False, reg=True)
    run.parts.sync_inference_weights()
    run.counters.skipped_updates += tally.skipped
    out = {k: float(np.mean(v)) for k, v in tally.values.items()}
    if "ratio_min" in tally.values:
        out["ratio_min"] = float(np.min(tally.values["ratio_min"]))
        out["ratio_max"] = float(np.max(tally.values["ratio_max"]))
    out.update(
        updates=tally.updates,
        reg_updates=tally.reg_updates,
        kl_stop=tally.kl_stop,
        critic_warmup=int(not train_planner),
        skipped_updates=run.counters.skipped_updates,
    )
    return out
