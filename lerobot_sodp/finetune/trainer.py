"""The fine-tune loop (docs/method.md §3), CleanRL style: setup, then per iteration rollout -> advantage ->
update, with evaluation, metrics and checkpoints around it.

Iterations first seed the target buffer (rollouts of the pre-trained planner with no planner update; the
critic, when there is one, is fitted on them), then fine-tune; every env step counts in `total_env_steps`,
seeding included (`seed_env_steps` says how many were seeding). The first `critic_warmup_iterations`
iterations of a run fit the critic only. Every iteration resets its envs with seeds derived
from (seed, rank, iteration) and runs `n_steps` chunks per env; episodes never span iterations, so a
checkpoint at an iteration boundary restores the run exactly (resume equivalence).
"""

from __future__ import annotations

import contextlib
import functools
import logging
import math
import signal
import time
from pathlib import Path

import numpy as np
import torch
from lerobot.policies.factory import make_pre_post_processors
from lerobot.utils.random_utils import get_rng_state, set_rng_state, set_seed
from tqdm import tqdm

from lerobot_sodp.constants import ACTION
from lerobot_sodp.envs.base import require_finetune_env
from lerobot_sodp.finetune import advantages as adv_lib
from lerobot_sodp.finetune import checkpoint as ckpt
from lerobot_sodp.finetune import objectives as obj
from lerobot_sodp.finetune.buffers import TaskTargetBuffers, episode_segments
from lerobot_sodp.finetune.chain import FineTunedChain
from lerobot_sodp.finetune.config import FinetunePipelineConfig
from lerobot_sodp.finetune.counters import RunCounters
from lerobot_sodp.finetune.distributed import Processes
from lerobot_sodp.finetune.metrics import MetricsLog, per_task_columns, plot_learning_curve
from lerobot_sodp.finetune.precision import flush_denormals, resolve_precision
from lerobot_sodp.finetune.rollout import (
    EnvGroups,
    EnvWorkerError,
    ObservationAdapter,
    RolloutInterruptedError,
    RolloutStorage,
    collect,
    evaluate,
    make_chunk_vector_env,
)
from lerobot_sodp.finetune.tasks import TaskReturnScalers, assign_tasks, task_columns, whiten_per_task
from lerobot_sodp.progress import interactive

logger = logging.getLogger(__name__)

METRICS_CSV = "metrics.csv"
LEARNING_CURVE = "learning_curve.png"


@contextlib.contextmanager
def update_threads(n: int | None):
    """torch intra-op threads set to `n` inside the block (None: unchanged)."""
    before = torch.get_num_threads()
    if n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def log_line(row: dict) -> str:
    """A metrics row as one log line; each success rate says how many episodes it is over."""
    counts = {"success_rate": row.get("episodes"), "eval_success_rate": row.get("eval_episodes")}
    parts = []
    for k, v in row.items():
        text = f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
        if counts.get(k) is not None:
            text += f" ({counts[k]} episodes)"
        parts.append(text)
    return " ".join(parts)


class Finetuner:
    def __init__(self, cfg: FinetunePipelineConfig, accelerator=None):
        from accelerate import Accelerator

        cfg.validate()
        self.cfg, ft = cfg, cfg.finetune
        self.ft = ft
        self.env_cfg = require_finetune_env(cfg.env)
        self.procs = Processes(accelerator or Accelerator(cpu=cfg.policy.device == "cpu"))
        self.acc = self.procs.acc
        self.rank, self.world, self.is_main = self.procs.rank, self.procs.world, self.procs.is_main
        self.device = self.procs.device
        self.procs.barrier()  # every process validated the output folder before anyone writes to it
        self.output_dir = Path(cfg.output_dir)
        if ft.torch_threads:
            torch.set_num_threads(ft.torch_threads)
        flush_denormals()
        set_seed(cfg.seed + self.rank)

        # ---- Policy, processors and the frozen pre-trained copy
        from lerobot_sodp.modeling_sodp import SODPPolicy

        resume_dir = ckpt.last_checkpoint_dir(self.output_dir).resolve() if cfg.resume else None
        load_from = ckpt.pretrained_dir(resume_dir) if resume_dir else Path(cfg.policy.pretrained_path)
        cfg.policy.device = self.device.type
        own_steps = cfg.policy.num_inference_steps
        cfg.policy.num_inference_steps = cfg.chain_steps  # the chain that is sampled, fine-tuned and saved
        self.precision = resolve_precision(ft.precision, self.device)
        logger.info(
            f"chain of {cfg.chain_steps} DDIM steps (the planner's own: {own_steps}); denoiser precision "
            f"{self.precision} in the update, fp32 in the rollout and evaluation"
        )
        self.policy = SODPPolicy.from_pretrained(load_from, config=cfg.policy).to(self.device)
        if not cfg.resume:
            self.policy.load_ema_into_model()  # fine-tune the weights the checkpoint is evaluated with
        self.policy.copy_weights_to_ema()
        self.policy.eval()
        self.preprocessor, self.postprocessor = make_pre_post_processors(
            self.policy.config,
            pretrained_path=str(load_from),
            preprocessor_overrides={"device_processor": {"device": self.device.type}},
        )
        pcfg = self.policy.config
        self.chain = FineTunedChain(
            self.policy.model,
            ft.ft_denoising_steps,
            log_prob_mask=self._log_prob_mask(),
            noise_clip=ft.noise_clip,
            log_prob_clamp=(ft.logprob_min, None) if ft.logprob_min is not None else None,
            precision=self.precision,
        )
        self.obs_keys = self.policy.observation_keys
        self.obs_shapes = {k: (pcfg.n_obs_steps, *pcfg.input_features[k].shape) for k in self.obs_keys}
        self.chain_shape = (pcfg.num_inference_steps + 1, pcfg.horizon, pcfg.action_feature.shape[0])
        self.log_prob_scale = 1.0 / self.chain.log_prob_dims if ft.logprob_reduction == "mean" else 1.0
        n_ft = len(self.chain.ft_indices)
        base = ft.clip_eps if ft.clip_eps_base is None else ft.clip_eps_base
        self.clip_eps = obj.denoising_clip_schedule(n_ft, ft.clip_eps, base, ft.clip_eps_rate).to(self.device)
        self.step_weights = obj.denoising_discount(n_ft, ft.gamma_denoising).to(self.device)
        self.adapter = ObservationAdapter(self.preprocessor, self.obs_keys)

        # ---- Tasks: env i runs env_tasks[i] (round-robin); with several, one planner learns them all
        self.tasks = self.env_cfg.task_names()
        self.env_tasks = assign_tasks(self.tasks, ft.n_envs)
        self.columns = task_columns(self.env_tasks)

        # ---- Optimizers (planner and critic apart), critic, reward scale, target buffer, pre-training data
        self.planner_params = list(self.policy.model.parameters())
        self.optimizers = {"planner": torch.optim.Adam(self.planner_params, lr=ft.lr, eps=1e-5)}
        self.critic, self.critic_params = None, []
        if ft.uses_critic:
            if not pcfg.state_input_keys:
                raise ValueError("--finetune.advantage=gae needs a state observation for the critic")
            in_dim = sum(math.prod(self.obs_shapes[k]) for k in pcfg.state_input_keys)
            with torch.random.fork_rng(devices=[]):  # the same initial critic on every process
                torch.manual_seed(cfg.seed)
                self.critic = obj.StateCritic(in_dim, ft.critic_hidden_dim).to(self.device)
            self.critic_params = list(self.critic.parameters())
            self.optimizers["critic"] = torch.optim.Adam(self.critic_params, lr=ft.critic_lr, eps=1e-5)
        self.return_scaler = TaskReturnScalers(self.tasks, ft.gamma) if ft.running_reward_scale else None
        self.target = (
            TaskTargetBuffers(self.tasks, ft.target_size, self.obs_shapes, self.chain_shape[1:])
            if ft.uses_target_buffer
            else None
        )
        # Chunks per regulariser batch: by default as many as a PPO minibatch's pairs come from.
        self.reg_batch_size = ft.reg_batch_size or max(1, ft.minibatch_size // len(self.chain.ft_indices))
        self.pretrain_batches = self._pretrain_batches() if ft.reg == "pretrain" else None

        # ---- Envs
        self.n_steps = ft.n_steps or math.ceil(self.env_cfg.episode_length / pcfg.n_action_steps)
        self.train_env = self._make_train_envs()
        self.eval_env, self.eval_env_tasks = None, []
        self.storage = RolloutStorage.allocate(
            self.n_steps, ft.n_envs, self.obs_shapes, self.chain_shape, len(self.chain.ft_indices)
        )

        # ---- Counters (restored on resume)
        self.counters = RunCounters()
        self.stop_requested = False
        if cfg.resume:
            self._restore(resume_dir)
        self.metrics = (
            MetricsLog(
                self.output_dir / METRICS_CSV,
                resume_iteration=self.counters.iteration if cfg.resume else None,
                extra_columns=per_task_columns(self.tasks),
            )
            if self.is_main
            else None
        )

    # ---- Setup helpers
    # --------------------------------------------------------------------------------------

    def _log_prob_mask(self) -> torch.Tensor | None:
        """(H, 1): 1 on the chunk's executed steps (`logprob_actions=executed`); None = the whole chunk."""
        if self.ft.logprob_actions == "chunk":
            return None
        cfg = self.cfg.policy
        mask = torch.zeros(cfg.horizon, 1)
        mask[cfg.executed_slice] = 1.0
        return mask.to(self.device)

    def _make_train_envs(self) -> EnvGroups:
        groups = self.ft.env_groups if self.ft.async_envs else 1

        def make(envs: range):
            tasks = [self.env_tasks[i] for i in envs]
            return self._make_env(tasks, terminate_on_success=self.ft.end_on_success)

        return EnvGroups(make, self.ft.n_envs, groups)

    def _make_env(self, tasks: list[str], terminate_on_success: bool | None = None):
        """A vector env whose env i runs tasks[i]. `terminate_on_success`: None keeps the env config's
        choice (evaluation)."""
        make_ones = [
            functools.partial(self.env_cfg.make_single_env, task, terminate_on_success=terminate_on_success)
            for task in tasks
        ]
        cfg = self.policy.config
        return make_chunk_vector_env(
            make_ones,
            cfg.n_obs_steps,
            cfg.n_action_steps,
            self.ft.async_envs,
            preload=self.env_cfg.worker_modules,
        )

    def _pretrain_batches(self):
        """reg=pretrain's batches: the pre-training loss's windows, gathered a batch at a time in memory."""
        from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
        from lerobot.datasets.factory import resolve_delta_timestamps

        from lerobot_sodp.data.loading.dataset import make_pretrain_dataset

        spec = self.ft.pretrain_dataset
        meta = LeRobotDatasetMetadata(spec.repo_id, root=spec.root)
        dataset = make_pretrain_dataset(
            spec.repo_id, root=spec.root, delta_timestamps=resolve_delta_timestamps(self.policy.config, meta)
        )
        generator = torch.Generator().manual_seed(self.cfg.seed + self.rank)
        loader = torch.utils.data.DataLoader(
            dataset,
            batch_size=self.reg_batch_size,
            shuffle=True,
            generator=generator,
        )
        while True:
            for batch in loader:
                out = self.preprocessor({k: batch[k] for k in [*self.obs_keys, ACTION]})
                yield {k: out[k] for k in self.obs_keys}, out[ACTION]

    def _rank_state(self) -> dict:
        return {
            "counters": self.counters.state_dict(),
            "rng": get_rng_state(),
            "target_buffer": self.target.state_dict() if self.target is not None else None,
            "return_scaler": self.return_scaler.state_dict() if self.return_scaler is not None else None,
        }

    def _restore(self, checkpoint_dir: Path) -> None:
        state = ckpt.load_training_state(
            checkpoint_dir, self.rank, self.optimizers, self.chain.frozen, self.critic
        )
        self.counters = RunCounters.from_state_dict(state["counters"])
        if self.target is not None and state["target_buffer"] is not None:
            self.target.load_state_dict(state["target_buffer"])
        if self.return_scaler is not None and state.get("return_scaler") is not None:
            self.return_scaler.load_state_dict(state["return_scaler"])
        set_rng_state(state["rng"])
        logger.info(
            f"Resumed from {checkpoint_dir} at iteration {self.counters.iteration}, "
            f"{self.counters.env_steps} env steps"
        )

    # ---- Phases
    # ---------------------------------------------------------------------------------------------

    def rollout(self) -> list[dict]:
        """Rollout phase, restarting crashed or hung env workers (the rollout is then redone identically)."""
        seeds = np.random.SeedSequence([self.cfg.seed, self.rank, self.counters.iteration]).generate_state(
            self.ft.n_envs
        )
        rng = get_rng_state()
        while True:
            try:
                return collect(
                    self.train_env,
                    [int(s) for s in seeds],
                    self.chain,
                    self.adapter,
                    self.postprocessor,
                    self.storage,
                    self.ft.env_timeout_s,
                    should_stop=(lambda: self.stop_requested) if self.world == 1 else None,
                )
            except RolloutInterruptedError:
                set_rng_state(rng)
                raise
            except EnvWorkerError as e:
                self.counters.env_restarts += 1
                if self.counters.env_restarts > self.ft.max_env_restarts:
                    raise RuntimeError(
                        f"env workers failed {self.counters.env_restarts} times (--finetune.max_env_restarts="
                        f"{self.ft.max_env_restarts}); last error: {e}"
                    ) from e
                logger.warning(f"env worker failure ({e}); restarting the envs and redoing the rollout")
                self.train_env.close(terminate=True)  # the workers may already be gone
                self.train_env = self._make_train_envs()
                set_rng_state(rng)

    def add_successes(self, storage: RolloutStorage) -> None:
        """Every successful episode (or successful part cut by the rollout's end) joins the target buffer,
        whole or up to its first successful chunk (`target_until_success`)."""
        for env, start, stop, success, _ in episode_segments(storage.dones, storage.chunk_success):
            if not success:
                continue
            if self.ft.target_until_success:
                stop = start + int(storage.chunk_success[start:stop, env].nonzero()[0, 0]) + 1
            self.target.add_episode(
                self.env_tasks[env],
                {k: v[start:stop, env] for k, v in storage.obs.items()},
                storage.chains[start:stop, env, -1],
            )

    def _values(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """V of observation windows with any leading shape (..., T_o, ...) -> (...)."""
        keys = self.policy.config.state_input_keys
        lead = obs[keys[0]].shape[: -len(self.obs_shapes[keys[0]])]
        flat = {k: obs[k].reshape(-1, *self.obs_shapes[k]).to(self.device) for k in keys}
        return self.critic(obj.StateCritic.features(flat, keys)).cpu().view(lead)

    @torch.no_grad()
    def advantages(
        self, storage: RolloutStorage
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """Advantage phase: (advantages, returns, values), each (T, N); returns/values only for gae.

        Rewards are divided by the running return std of their task, then multiplied by the constant
        reward_scale (in this order, as DPPO: a constant applied first would cancel in the std); GAE
        bootstraps time-limit truncations from V(last window) and stops the return at true terminations
        only. Advantages are standardised within each task."""
        rewards = storage.rewards
        if self.return_scaler is not None:
            rewards = self.return_scaler.update_and_scale(
                rewards, storage.dones, self.columns, reduce_sum=self.procs.sum
            )
        rewards = rewards * self.ft.reward_scale
        if self.critic is None:
            return whiten_per_task(rewards, self.columns), None, None
        values = self._values(storage.obs)
        next_values = adv_lib.next_state_values(
            values,
            self._values(storage.next_obs),
            self._values(storage.final_obs),
            storage.terminated,
            storage.truncated,
        )
        adv, returns = adv_lib.gae(
            rewards, values, next_values, storage.dones, self.ft.gamma, self.ft.gae_lambda
        )
        return whiten_per_task(adv, self.columns), returns, values

    def regulariser(
        self, obs: dict, x_t: torch.Tensor | None, step: torch.Tensor | None
    ) -> torch.Tensor | None:
        """The regulariser's loss on this minibatch of (state, fine-tuned step) pairs, or None when it has
        nothing to act on (none; an empty target buffer). bc and pretrain draw chunks of their own data."""
        ft, model = self.ft, self.policy.model
        if ft.reg == "bc":
            if len(self.target) == 0:
                return None
            t_obs, t_chunks = self.target.sample(self.reg_batch_size)
            t_obs = {k: v.to(self.device) for k, v in t_obs.items()}
            with self.chain.autocast():
                return obj.bc_loss(model, t_obs, t_chunks.to(self.device))
        if ft.reg == "kl":
            step = step.to(self.device)
            return obj.pair_kl_to_reference(
                model, self.chain.frozen, obs, x_t, self.chain.step_t[step], self.chain.step_t_prev[step],
                autocast=self.chain.autocast(),
            )  # fmt: skip
        if ft.reg == "pretrain":
            p_obs, p_actions = next(self.pretrain_batches)
            with self.chain.autocast():
                return obj.bc_loss(model, p_obs, p_actions)
        return None

    def _apply(self, planner_loss: torch.Tensor | None, critic_loss: torch.Tensor | None) -> dict | None:
        """Backward, average over processes, clip planner and critic apart, step the optimizers whose loss
        is given. A non-finite loss or gradient skips the step on every process (returns None)."""
        losses = [x for x in (planner_loss, critic_loss) if x is not None]
        total = sum(losses)
        if not self.procs.all_finite(total):
            logger.warning(f"non-finite loss ({total.item()}): update skipped")
            return None
        for opt in self.optimizers.values():
            opt.zero_grad(set_to_none=True)
        total.backward()
        norms = {}
        for name, params, loss in (
            ("planner", self.planner_params, planner_loss),
            ("critic", self.critic_params, critic_loss),
        ):
            if loss is None:
                continue
            self.procs.average_gradients(params)
            norms[name] = torch.nn.utils.clip_grad_norm_(params, self.ft.max_grad_norm)
        if not all(torch.isfinite(n) for n in norms.values()):
            logger.warning("non-finite gradient: update skipped")
            return None
        for name in norms:
            self.optimizers[name].step()
        return {f"{name}_grad_norm": float(n) for name, n in norms.items()}

    def update(
        self,
        storage: RolloutStorage,
        advantages: torch.Tensor,
        returns: torch.Tensor | None = None,
        train_planner: bool = True,
    ) -> dict[str, float]:
        """Update phase: update_epochs passes over the rollout's (chunk, fine-tuned step) pairs in
        minibatches, each evaluated in one denoiser call, with the critic fitted on as many chunk minibatches
        beside them; EMA kept equal to the weights. `train_planner=False` (seeding, critic warm-up) fits the
        critic only. With `reg_timing=after` the regulariser takes its steps (as many as the PPO phase took)
        after the PPO epochs, alone. `target_kl` ends the PPO epochs at the first minibatch beyond it."""
        ft = self.ft
        obs = {k: v.flatten(0, 1) for k, v in storage.obs.items()}
        chains, old_log_probs = storage.chains.flatten(0, 1), storage.log_probs.flatten(0, 1)
        adv = advantages.flatten()
        ret = returns.flatten() if returns is not None else None
        n_chunks, n_ft = old_log_probs.shape
        n_pairs = n_chunks * n_ft
        n_minibatches = max(1, math.ceil(n_pairs / ft.minibatch_size))
        chain_index = torch.tensor(self.chain.ft_indices)  # the chain state each fine-tuned step starts from
        joint = ft.reg_timing == "joint" or not ft.uses_ppo
        logs: dict[str, list[float]] = {}
        counts = {"updates": 0, "skipped": 0, "reg_updates": 0, "kl_stop": 0}

        def step(pairs: torch.Tensor | None, chunks: torch.Tensor | None, ppo: bool, reg: bool) -> bool:
            """One gradient step; False when target_kl stops the update here (no step taken)."""
            terms: dict[str, torch.Tensor] = {}
            mb_obs, x_t, k = {}, None, None
            if pairs is not None:
                chunk, k = pairs // n_ft, pairs % n_ft
                mb_obs = {key: v[chunk].to(self.device) for key, v in obs.items()}
                x_t = chains[chunk, chain_index[k]].to(self.device)
            if ppo:
                x_next = chains[chunk, chain_index[k] + 1].to(self.device)
                new_log_probs = self.chain.pair_log_probs(mb_obs, x_t, x_next, k)
                terms["ppo"], stats = obj.ppo_loss(
                    new_log_probs,
                    old_log_probs[chunk, k].to(self.device),
                    adv[chunk].to(self.device) * self.step_weights[k.to(self.device)],
                    self.clip_eps[k.to(self.device)],
                    log_prob_scale=self.log_prob_scale,
                )
                for key, value in stats.items():
                    logs.setdefault(key, []).append(value)
                if ft.target_kl is not None and self.procs.mean(stats["approx_kl"]) > ft.target_kl:
                    counts["kl_stop"] = 1
                    return False
            if reg:
                reg_loss = self.regulariser(mb_obs, x_t, k)
                if reg_loss is not None:
                    terms["reg"] = reg_loss
            planner_loss = None
            if "ppo" in terms or "reg" in terms:
                planner_loss = terms.get("ppo", 0.0) + ft.bc_weight * terms.get("reg", 0.0)
            critic_loss = None
            if chunks is not None:
                c_obs = {key: obs[key][chunks].to(self.device) for key in self.policy.config.state_input_keys}
                feats = obj.StateCritic.features(c_obs, self.policy.config.state_input_keys)
                critic_loss = 0.5 * (self.critic(feats) - ret[chunks].to(self.device)).pow(2).mean()
                terms["value"] = critic_loss
            if planner_loss is None and critic_loss is None:
                return True
            applied = self._apply(planner_loss, critic_loss)
            if applied is None:
                counts["skipped"] += 1
                return True
            counts["updates"] += 1
            counts["reg_updates"] += int("reg" in terms)
            for key, value in applied.items():
                logs.setdefault(key, []).append(value)
            if planner_loss is not None:
                logs.setdefault("loss_total", []).append(float(planner_loss.detach()))
            for key, value in terms.items():
                logs.setdefault(f"loss_{key}", []).append(value.item())
            return True

        with_ppo = train_planner and ft.uses_ppo
        with_reg = train_planner and joint
        minibatches = 0
        for _epoch in range(ft.update_epochs):
            pair_batches = torch.randperm(n_pairs).tensor_split(n_minibatches)
            # The critic's chunk minibatches, one beside each pair minibatch (reused when there are fewer).
            chunk_batches = (
                torch.randperm(n_chunks).tensor_split(min(n_minibatches, n_chunks))
                if self.critic is not None
                else None
            )
            stopped = False
            for i, pairs in enumerate(pair_batches):
                chunks = chunk_batches[i % len(chunk_batches)] if chunk_batches is not None else None
                needs_pairs = with_ppo or (with_reg and ft.reg == "kl")
                if not step(pairs if needs_pairs else None, chunks, with_ppo, with_reg):
                    stopped = True
                    break
                minibatches += 1
            if stopped:
                break
        if train_planner and not joint:
            for _ in range(minibatches):
                pairs = torch.randint(0, n_pairs, (min(ft.minibatch_size, n_pairs),))
                step(pairs if ft.reg == "kl" else None, None, False, True)
        updates, skipped, reg_updates = counts["updates"], counts["skipped"], counts["reg_updates"]
        self.policy.copy_weights_to_ema()
        self.counters.skipped_updates += skipped
        out = {k: float(np.mean(v)) for k, v in logs.items()}
        if "ratio_min" in logs:
            out["ratio_min"], out["ratio_max"] = (
                float(np.min(logs["ratio_min"])),
                float(np.max(logs["ratio_max"])),
            )
        out.update(
            updates=updates,
            reg_updates=reg_updates,
            kl_stop=counts["kl_stop"],
            critic_warmup=int(not train_planner),
            skipped_updates=self.counters.skipped_updates,
        )
        return out

    def evaluate(self, final: bool = False) -> dict[str, float]:
        """Deterministic evaluation: n_eval_episodes per task during the run, final_eval_episodes at its end
        (the protocol of the README's lerobot-eval); `eval_episodes` says how many were scored."""
        ft = self.ft
        episodes = (ft.final_eval_episodes or ft.n_eval_episodes) if final else ft.n_eval_episodes
        if self.eval_env is None:  # the env config's own episode ends, as lerobot-eval runs them
            per_task = ft.n_eval_envs or max(1, min(ft.n_envs // len(self.tasks), ft.n_eval_episodes))
            self.eval_env_tasks = assign_tasks(self.tasks, per_task * len(self.tasks))
            self.eval_env = self._make_env(self.eval_env_tasks)
        result = evaluate(
            self.eval_env,
            self.policy,
            self.adapter,
            self.postprocessor,
            episodes,
            seed=self.cfg.seed + 1_000_000,
            timeout=ft.env_timeout_s,
            env_tasks=self.eval_env_tasks,
        )
        return {**result, "eval_episodes": episodes * len(self.tasks)}

    def save(self) -> Path | None:
        when = f"at env step {self.counters.env_steps}"
        if self.procs.check_weights_agree([*self.planner_params, *self.critic_params], when):
            logger.info(f"weights identical on {self.world} processes {when}")
        states = self.procs.gather_objects(self._rank_state())
        path = None
        if self.is_main:
            path = ckpt.save_checkpoint(
                self.output_dir,
                self.counters.env_steps,
                self.ft.total_env_steps,
                policy=self.policy,
                preprocessor=self.preprocessor,
                postprocessor=self.postprocessor,
                cfg=self.cfg,
                optimizers=self.optimizers,
                frozen=self.chain.frozen,
                critic=self.critic,
                rank_states=states,
            )
            plot_learning_curve(
                self.output_dir / METRICS_CSV, self.output_dir / LEARNING_CURVE, title=", ".join(self.tasks)
            )
            logger.info(f"Checkpoint {path}")
        self.procs.barrier()
        return path

    # ---- The loop
    # -------------------------------------------------------------------------------------------

    def _seeding(self) -> bool:
        """Seed while fewer than n_init_episodes per task ran, and on while some task's target buffer is
        still empty, up to max_init_episodes per task (n_init_episodes=0: no seeding). The tasks share the
        envs evenly, so per task is the total over the number of tasks. Decided on sums over processes, so
        all of them seed (or update) together."""
        if self.target is None or self.ft.n_init_episodes == 0:
            return False
        n_tasks = len(self.tasks)
        episodes = self.procs.sum(self.counters.seed_episodes)
        if episodes < self.ft.n_init_episodes * n_tasks:
            return True
        sizes = self.target.sizes()
        empty = any(self.procs.sum(sizes[t]) == 0 for t in self.tasks)
        return empty and episodes < self.ft.max_init_episodes * n_tasks

    def iterate(self) -> dict:
        """One iteration (seeding or fine-tuning); returns its metrics row."""
        t0 = time.perf_counter()
        c = self.counters
        seeding = self._seeding()
        episodes = self.rollout()  # ---- rollout
        steps = self.procs.sum(int(self.storage.env_steps.sum()))
        if self.target is not None:
            self.add_successes(self.storage)
        row: dict = {"phase": "seed" if seeding else "train"}
        if not seeding or self.critic is not None:  # seeding rollouts fit the critic too
            advantages, returns, values = self.advantages(self.storage)  # ---- advantage
            # The first critic_warmup_iterations of the run (seeding or not) fit the critic alone.
            train_planner = not seeding and not (
                self.critic is not None and c.iteration < self.ft.critic_warmup_iterations
            )
            with update_threads(self.ft.update_threads):
                row.update(self.update(self.storage, advantages, returns, train_planner))  # ---- update
            if values is not None:
                row["explained_variance"] = adv_lib.explained_variance(values.flatten(), returns.flatten())
            if self.return_scaler is not None:
                row["return_scale"] = self.return_scaler.std
        c.env_steps += int(steps)
        if seeding:
            c.seed_episodes += len(episodes)
            c.seed_env_steps += int(steps)
        else:
            c.train_iterations += 1
        c.iteration += 1
        n_done = self.procs.sum(len(episodes))
        n_success = self.procs.sum(sum(e["success"] for e in episodes))
        sum_return = self.procs.sum(sum(e["return"] for e in episodes))
        row.update(
            iteration=c.iteration,
            env_steps=c.env_steps,
            seed_env_steps=c.seed_env_steps,
            episodes=int(n_done),
            success_rate=n_success / n_done if n_done else float("nan"),
            mean_return=sum_return / n_done if n_done else float("nan"),
            mean_chunk_reward=float(self.storage.rewards.mean()),
            target_buffer_size=len(self.target) if self.target is not None else 0,
            target_buffer_episodes=self.target.n_episodes_added if self.target is not None else 0,
            env_restarts=c.env_restarts,
            skipped_updates=c.skipped_updates,
            env_steps_per_s=steps / (time.perf_counter() - t0),
        )
        if len(self.tasks) > 1:
            row.update(self._per_task_row(episodes))
        return row

    def _per_task_row(self, episodes: list[dict]) -> dict:
        """Each task's training success rate (summed over processes) and target buffer size."""
        row = {}
        sizes = self.target.sizes() if self.target is not None else {}
        for t in self.tasks:
            mine = [e for e in episodes if self.env_tasks[e["env"]] == t]
            n_done = self.procs.sum(len(mine))
            n_success = self.procs.sum(sum(e["success"] for e in mine))
            row[f"success_rate/{t}"] = n_success / n_done if n_done else float("nan")
            if self.target is not None:
                row[f"target_buffer_size/{t}"] = sizes[t]
        return row

    def _request_stop(self, signum, _frame) -> None:
        logger.warning(f"signal {signal.Signals(signum).name}: writing a final checkpoint, then stopping")
        self.stop_requested = True

    def run(self) -> Path | None:
        """Fine-tune until total_env_steps (or a signal); returns the last checkpoint folder (main
        process)."""
        ft = self.ft
        previous = {s: signal.signal(s, self._request_stop) for s in (signal.SIGINT, signal.SIGTERM)}
        progress = tqdm(
            total=ft.total_env_steps, initial=min(self.counters.env_steps, ft.total_env_steps), unit="step",
            desc="fine-tune", disable=not self.is_main or not interactive(), dynamic_ncols=True,
        )  # fmt: skip
        last_saved_iteration = self.counters.iteration if self.cfg.resume else -1
        path = ckpt.last_checkpoint_dir(self.output_dir).resolve() if self.cfg.resume else None
        saved = self.cfg.resume
        if not self.cfg.resume and ft.eval_freq >= 0:
            # The pre-trained planner's success: the learning curve's starting point (iteration 0).
            if self.is_main:
                row0 = {"phase": "pretrained", "iteration": 0, "env_steps": 0, **self.evaluate()}
                self.metrics.append(row0)
            self.procs.barrier()
        try:
            while self.counters.env_steps < ft.total_env_steps:
                try:
                    row = self.iterate()
                except RolloutInterruptedError:
                    break
                done = self.counters.env_steps >= ft.total_env_steps
                stop = self.procs.sum(float(self.stop_requested)) > 0
                train = row["phase"] == "train"
                due_eval = train and ft.eval_freq > 0 and self.counters.train_iterations % ft.eval_freq == 0
                if due_eval or (done and ft.eval_freq >= 0):
                    if self.is_main:
                        row.update(self.evaluate(final=done))
                    self.procs.barrier()
                if self.is_main:
                    self.metrics.append(row)
                    progress.update(min(self.counters.env_steps, ft.total_env_steps) - progress.n)
                    postfix = {"success": f"{row['success_rate']:.2f}", "phase": row["phase"]}
                    if "eval_success_rate" in row:
                        postfix["eval"] = f"{row['eval_success_rate']:.2f}"
                    progress.set_postfix(postfix)
                    logger.info(log_line(row))
                due_save = train and ft.save_freq > 0 and self.counters.train_iterations % ft.save_freq == 0
                if due_save or done or stop:
                    path, saved = self.save(), True
                    last_saved_iteration = self.counters.iteration
                if stop:
                    self.stop_requested = True
                    break
            if self.stop_requested and last_saved_iteration != self.counters.iteration:
                path = self.save()  # interrupted during a rollout: the last completed iteration is saved
            if not saved:  # e.g. interrupted before the first iteration ended
                path = self.save()
        finally:
            progress.close()
            for s, handler in previous.items():
                signal.signal(s, handler)
        return path

    def close(self) -> None:
        for env in (self.train_env, self.eval_env):
            if env is not None:
                with contextlib.suppress(Exception):  # closing dead workers must not mask the real error
                    env.close()
