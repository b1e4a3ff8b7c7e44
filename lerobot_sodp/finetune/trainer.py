"""The fine-tune loop (SODP.md §3), CleanRL style: setup, then per iteration rollout -> advantage -> update,
with evaluation, metrics and checkpoints around it.

Iterations first seed the target buffer (rollouts of the pre-trained planner, no update; their env steps are
counted apart, in `seed_env_steps`), then fine-tune until `total_env_steps`. Every iteration resets its envs
with seeds derived from (seed, rank, iteration) and runs `n_steps` chunks per env; episodes never span
iterations, so a checkpoint at an iteration boundary restores the run exactly (resume equivalence).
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
from lerobot_sodp.finetune import checkpoint as ckpt
from lerobot_sodp.finetune import objectives as obj
from lerobot_sodp.finetune.buffers import TargetBuffer, episode_segments
from lerobot_sodp.finetune.chain import FineTunedChain
from lerobot_sodp.finetune.config import FinetunePipelineConfig
from lerobot_sodp.finetune.metrics import MetricsLog, plot_learning_curve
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

logger = logging.getLogger(__name__)

METRICS_CSV = "metrics.csv"
LEARNING_CURVE = "learning_curve.png"


def _episode_length(env_cfg) -> int:
    length = getattr(env_cfg, "episode_length", None)
    if length is None:
        env = env_cfg.make_single_env()
        length = env.unwrapped._max_episode_steps
        env.close()
    return int(length)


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


class Finetuner:
    def __init__(self, cfg: FinetunePipelineConfig, accelerator=None):
        from accelerate import Accelerator

        cfg.validate()
        self.cfg, ft = cfg, cfg.finetune
        self.ft = ft
        self.acc = accelerator or Accelerator(cpu=cfg.policy.device == "cpu")
        self.rank, self.world = self.acc.process_index, self.acc.num_processes
        self.is_main = self.acc.is_main_process
        self.device = self.acc.device
        self.acc.wait_for_everyone()  # every process validated the output folder before anyone writes to it
        self.output_dir = Path(cfg.output_dir)
        if ft.torch_threads:
            torch.set_num_threads(ft.torch_threads)
        set_seed(cfg.seed + self.rank)

        # ---- Policy, processors and the frozen pre-trained copy
        from lerobot_sodp.modeling_sodp import SODPPolicy

        resume_dir = ckpt.last_checkpoint_dir(self.output_dir).resolve() if cfg.resume else None
        load_from = ckpt.pretrained_dir(resume_dir) if resume_dir else Path(cfg.policy.pretrained_path)
        cfg.policy.chain_min_std = ft.min_std  # the sampler's std floor, recorded in the saved config
        cfg.policy.device = self.device.type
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
        self.chain = FineTunedChain(self.policy, ft.ft_denoising_steps)
        pcfg = self.policy.config
        self.obs_keys = self.policy.observation_keys
        self.obs_shapes = {k: (pcfg.n_obs_steps, *pcfg.input_features[k].shape) for k in self.obs_keys}
        self.chain_shape = (pcfg.num_inference_steps + 1, pcfg.horizon, pcfg.action_feature.shape[0])
        chunk_dims = pcfg.horizon * pcfg.action_feature.shape[0]
        self.log_prob_scale = 1.0 / chunk_dims if ft.logprob_reduction == "mean" else 1.0
        self.adapter = ObservationAdapter(self.preprocessor, self.obs_keys)

        # ---- Critic (gae), optimizer, target buffer, pre-training data (reg=pretrain)
        self.critic = None
        groups = [{"params": list(self.policy.model.parameters()), "lr": ft.lr}]
        if ft.advantage == "gae":
            if not pcfg.state_input_keys:
                raise ValueError("--finetune.advantage=gae needs a state observation for the critic")
            in_dim = sum(math.prod(self.obs_shapes[k]) for k in pcfg.state_input_keys)
            self.critic = obj.StateCritic(in_dim, ft.critic_hidden_dim).to(self.device)
            groups.append({"params": list(self.critic.parameters()), "lr": ft.critic_lr})
        self.params = [p for g in groups for p in g["params"]]
        self.optimizer = torch.optim.Adam(groups, eps=1e-5)
        self.target = (
            TargetBuffer(ft.target_size, self.obs_shapes, self.chain_shape[1:])
            if ft.uses_target_buffer
            else None
        )
        self.pretrain_batches = self._pretrain_batches() if ft.reg == "pretrain" else None

        # ---- Envs
        self.env_cfg = cfg.env
        tasks = self.env_cfg.task_names()
        if len(tasks) != 1:
            raise ValueError(
                f"fine-tuning is per task: --env.task names {len(tasks)} tasks ({tasks}); give one."
            )
        self.task = tasks[0]
        self.n_steps = ft.n_steps or math.ceil(_episode_length(self.env_cfg) / pcfg.n_action_steps)
        self.train_env = self._make_train_envs()
        self.eval_env = None
        self.storage = RolloutStorage.allocate(
            self.n_steps, ft.n_envs, self.obs_shapes, self.chain_shape, len(self.chain.ft_indices)
        )

        # ---- Counters (restored on resume)
        self.iteration = 0  # seed + train iterations done
        self.train_iterations = 0
        self.env_steps = 0  # fine-tune env steps, all processes
        self.seed_env_steps = 0
        self.seed_episodes = 0  # this process's seeding episodes
        self.env_restarts = 0
        self.skipped_updates = 0
        self.stop_requested = False
        if cfg.resume:
            self._restore(resume_dir)
        self.metrics = (
            MetricsLog(self.output_dir / METRICS_CSV, resume_iteration=self.iteration if cfg.resume else None)
            if self.is_main
            else None
        )

    # ---- Setup helpers
    # --------------------------------------------------------------------------------------

    def _make_train_envs(self) -> EnvGroups:
        groups = self.ft.env_groups if self.ft.async_envs else 1
        return EnvGroups(self._make_env, self.ft.n_envs, groups)

    def _make_env(self, n_envs: int):
        make_one = functools.partial(self.env_cfg.make_single_env, self.task)
        cfg = self.policy.config
        return make_chunk_vector_env(
            make_one,
            n_envs,
            cfg.n_obs_steps,
            cfg.n_action_steps,
            self.ft.async_envs,
            preload=getattr(self.env_cfg, "worker_modules", ()),
        )

    def _pretrain_batches(self):
        from lerobot.datasets.factory import resolve_delta_timestamps
        from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

        spec = self.ft.pretrain_dataset
        meta = LeRobotDatasetMetadata(spec.repo_id, root=spec.root)
        dataset = LeRobotDataset(
            spec.repo_id, root=spec.root, delta_timestamps=resolve_delta_timestamps(self.policy.config, meta)
        )
        generator = torch.Generator().manual_seed(self.cfg.seed + self.rank)
        loader = torch.utils.data.DataLoader(
            dataset,
            batch_size=self.ft.reg_batch_size or self.ft.minibatch_size,
            shuffle=True,
            generator=generator,
        )
        while True:
            for batch in loader:
                out = self.preprocessor({k: batch[k] for k in [*self.obs_keys, ACTION]})
                yield {k: out[k] for k in self.obs_keys}, out[ACTION]

    def _rank_state(self) -> dict:
        return {
            "iteration": self.iteration,
            "train_iterations": self.train_iterations,
            "env_steps": self.env_steps,
            "seed_env_steps": self.seed_env_steps,
            "seed_episodes": self.seed_episodes,
            "env_restarts": self.env_restarts,
            "skipped_updates": self.skipped_updates,
            "rng": get_rng_state(),
            "target_buffer": self.target.state_dict() if self.target is not None else None,
        }

    def _restore(self, checkpoint_dir: Path) -> None:
        state = ckpt.load_training_state(
            checkpoint_dir, self.rank, self.optimizer, self.chain.frozen, self.critic
        )
        for key in (
            "iteration",
            "train_iterations",
            "env_steps",
            "seed_env_steps",
            "seed_episodes",
            "env_restarts",
            "skipped_updates",
        ):
            setattr(self, key, state[key])
        if self.target is not None and state["target_buffer"] is not None:
            self.target.load_state_dict(state["target_buffer"])
        set_rng_state(state["rng"])
        logger.info(
            f"Resumed from {checkpoint_dir} at iteration {self.iteration}, {self.env_steps} env steps"
        )

    # ---- Phases
    # ---------------------------------------------------------------------------------------------

    def rollout(self) -> list[dict]:
        """Rollout phase, restarting crashed or hung env workers (the rollout is then redone identically)."""
        seeds = np.random.SeedSequence([self.cfg.seed, self.rank, self.iteration]).generate_state(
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
                self.env_restarts += 1
                if self.env_restarts > self.ft.max_env_restarts:
                    raise RuntimeError(
                        f"env workers failed {self.env_restarts} times (--finetune.max_env_restarts="
                        f"{self.ft.max_env_restarts}); last error: {e}"
                    ) from e
                logger.warning(f"env worker failure ({e}); restarting the envs and redoing the rollout")
                self.train_env.close(terminate=True)  # the workers may already be gone
                self.train_env = self._make_train_envs()
                set_rng_state(rng)

    def add_successes(self, storage: RolloutStorage) -> None:
        """Every successful episode (or successful part cut by the rollout's end) joins the target buffer."""
        for env, start, stop, success, _ in episode_segments(storage.dones, storage.chunk_success):
            if success:
                self.target.add_episode(
                    {k: v[start:stop, env] for k, v in storage.obs.items()},
                    storage.chains[start:stop, env, -1],
                )

    def advantages(
        self, storage: RolloutStorage
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """Advantage phase: (advantages, returns, values), each (T, N); returns/values only for gae."""
        rewards = storage.rewards * self.ft.reward_scale
        if self.ft.advantage == "whiten":
            return obj.whiten(rewards), None, None
        keys = self.policy.config.state_input_keys
        with torch.no_grad():
            feats = obj.StateCritic.features({k: v.flatten(0, 1) for k, v in storage.obs.items()}, keys)
            values = self.critic(feats.to(self.device)).cpu().view_as(rewards)
            next_value = self.critic(obj.StateCritic.features(storage.next_obs, keys).to(self.device)).cpu()
        adv, returns = obj.gae(rewards, values, storage.dones, next_value, self.ft.gamma, self.ft.gae_lambda)
        return obj.whiten(adv), returns, values

    def regulariser(self, obs: dict, chains: torch.Tensor) -> torch.Tensor | None:
        ft, model = self.ft, self.policy.model
        if ft.reg == "bc":
            if len(self.target) == 0:
                return None
            t_obs, t_chunks = self.target.sample(ft.reg_batch_size or ft.minibatch_size)
            t_obs = {k: v.to(self.device) for k, v in t_obs.items()}
            return obj.bc_loss(self.policy, model, t_obs, t_chunks.to(self.device))
        if ft.reg == "kl":
            return obj.step_kl_to_reference(
                self.policy, model, self.chain.frozen, obs, chains, self.chain.ft_indices
            )
        if ft.reg == "pretrain":
            p_obs, p_actions = next(self.pretrain_batches)
            return obj.bc_loss(self.policy, model, p_obs, p_actions)
        return None

    def _apply(self, loss: torch.Tensor) -> tuple[bool, float]:
        """Backward + all-reduce + clip + step; a non-finite loss or gradient skips the step on every
        process."""
        finite = torch.tensor(float(torch.isfinite(loss.detach()).all()), device=self.device)
        if self.world > 1:
            finite = self.acc.reduce(finite, reduction="mean")
        if finite.item() < 1.0:
            logger.warning(f"non-finite loss ({loss.item()}): update skipped")
            return False, float("nan")
        self.optimizer.zero_grad(set_to_none=False)
        loss.backward()
        grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in self.params]
        if self.world > 1:
            flat = self.acc.reduce(torch.cat([g.flatten() for g in grads]), reduction="mean")
            offset = 0
            for p, g in zip(self.params, grads):
                p.grad = flat[offset : offset + g.numel()].view_as(g).clone()
                offset += g.numel()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.params, self.ft.max_grad_norm)
        if not torch.isfinite(grad_norm):
            logger.warning("non-finite gradient: update skipped")
            self.optimizer.zero_grad(set_to_none=False)
            return False, float("nan")
        self.optimizer.step()
        return True, float(grad_norm)

    def update(
        self, storage: RolloutStorage, advantages: torch.Tensor, returns: torch.Tensor | None = None
    ) -> dict[str, float]:
        """Update phase: update_epochs passes over the rollout in minibatches; EMA kept equal to the
        weights."""
        ft = self.ft
        n = advantages.numel()
        obs = {k: v.flatten(0, 1) for k, v in storage.obs.items()}
        chains, old_log_probs = storage.chains.flatten(0, 1), storage.log_probs.flatten(0, 1)
        adv = advantages.flatten()
        ret = returns.flatten() if returns is not None else None
        logs: dict[str, list[float]] = {}
        updates = skipped = 0
        for _epoch in range(ft.update_epochs):
            perm = torch.randperm(n)
            epoch_kl = []
            for start in range(0, n, ft.minibatch_size):
                idx = perm[start : start + ft.minibatch_size]
                mb_obs = {k: v[idx].to(self.device) for k, v in obs.items()}
                mb_chains = chains[idx].to(self.device)
                terms: dict[str, torch.Tensor] = {}
                if ft.ppo_weight > 0:
                    new_log_probs = self.chain.log_probs(mb_obs, mb_chains)
                    terms["ppo"], stats = obj.ppo_loss(
                        new_log_probs,
                        old_log_probs[idx].to(self.device),
                        adv[idx].to(self.device),
                        ft.clip_eps,
                        log_prob_scale=self.log_prob_scale,
                    )
                    for key, value in stats.items():
                        logs.setdefault(key, []).append(value)
                    epoch_kl.append(stats["approx_kl"])
                reg = self.regulariser(mb_obs, mb_chains)
                if reg is not None:
                    terms["reg"] = reg
                if self.critic is not None:
                    feats = obj.StateCritic.features(mb_obs, self.policy.config.state_input_keys)
                    terms["value"] = 0.5 * (self.critic(feats) - ret[idx].to(self.device)).pow(2).mean()
                if not terms:
                    continue
                loss = (
                    ft.ppo_weight * terms.get("ppo", 0.0)
                    + ft.bc_weight * terms.get("reg", 0.0)
                    + ft.value_coef * terms.get("value", 0.0)
                )
                applied, grad_norm = self._apply(loss)
                if not applied:
                    skipped += 1
                    continue
                updates += 1
                logs.setdefault("grad_norm", []).append(grad_norm)
                logs.setdefault("loss_total", []).append(loss.item())
                for key, value in terms.items():
                    logs.setdefault(f"loss_{key}", []).append(value.item())
            if ft.target_kl is not None and epoch_kl and float(np.mean(epoch_kl)) > ft.target_kl:
                break
        self.policy.copy_weights_to_ema()
        self.skipped_updates += skipped
        out = {k: float(np.mean(v)) for k, v in logs.items()}
        if "ratio_min" in logs:
            out["ratio_min"], out["ratio_max"] = (
                float(np.min(logs["ratio_min"])),
                float(np.max(logs["ratio_max"])),
            )
        out.update(updates=updates, skipped_updates=self.skipped_updates)
        return out

    def evaluate(self) -> dict[str, float]:
        ft = self.ft
        if self.eval_env is None:
            self.eval_env = self._make_env(ft.n_eval_envs or min(ft.n_envs, ft.n_eval_episodes))
        return evaluate(
            self.eval_env,
            self.policy,
            self.adapter,
            self.postprocessor,
            ft.n_eval_episodes,
            seed=self.cfg.seed + 1_000_000,
            timeout=ft.env_timeout_s,
        )

    def save(self) -> Path | None:
        from accelerate.utils import gather_object

        self._check_processes_agree()
        states = gather_object([self._rank_state()]) if self.world > 1 else [self._rank_state()]
        path = None
        if self.is_main:
            path = ckpt.save_checkpoint(
                self.output_dir,
                self.env_steps,
                self.ft.total_env_steps,
                policy=self.policy,
                preprocessor=self.preprocessor,
                postprocessor=self.postprocessor,
                cfg=self.cfg,
                optimizer=self.optimizer,
                frozen=self.chain.frozen,
                critic=self.critic,
                rank_states=states,
            )
            plot_learning_curve(
                self.output_dir / METRICS_CSV, self.output_dir / LEARNING_CURVE, title=self.task
            )
            logger.info(f"Checkpoint {path}")
        self.acc.wait_for_everyone()
        return path

    def _check_processes_agree(self) -> None:
        """Every step applies the same averaged gradient on every process, so all hold the same weights and
        rank 0's checkpoint stands for all of them; a mismatch fails the run instead of being saved."""
        if self.world == 1:
            return
        with torch.no_grad():
            digest = torch.stack(
                [sum(p.double().sum() for p in self.params), sum(p.double().abs().sum() for p in self.params)]
            )
        digests = self.acc.gather(digest.to(self.device).unsqueeze(0))  # (world, 2)
        if not bool((digests == digests[0]).all()):
            raise RuntimeError(
                f"the {self.world} processes' weights differ at env step {self.env_steps} "
                f"(sum, sum|w| per process: {digests.tolist()}); their gradients were not averaged alike"
            )
        logger.info(f"weights identical on {self.world} processes at env step {self.env_steps}")

    def _sum_over_processes(self, value: float) -> float:
        if self.world == 1:
            return value
        return float(self.acc.reduce(torch.tensor(float(value), device=self.device), reduction="sum").item())

    # ---- The loop
    # -------------------------------------------------------------------------------------------

    def _seeding(self) -> bool:
        # decided on the sum over processes, so that all of them seed (or update) in the same iterations
        if self.target is None:
            return False
        return self._sum_over_processes(self.seed_episodes) < self.ft.n_init_episodes

    def iterate(self) -> dict:
        """One iteration (seeding or fine-tuning); returns its metrics row."""
        t0 = time.perf_counter()
        seeding = self._seeding()
        episodes = self.rollout()  # ---- rollout
        steps = self._sum_over_processes(int(self.storage.env_steps.sum()))
        if self.target is not None:
            self.add_successes(self.storage)
        row: dict = {"phase": "seed" if seeding else "train"}
        if seeding:
            self.seed_episodes += len(episodes)
            self.seed_env_steps += int(steps)
        else:
            advantages, returns, values = self.advantages(self.storage)  # ---- advantage
            with update_threads(self.ft.update_threads):
                row.update(self.update(self.storage, advantages, returns))  # ---- update
            if values is not None:
                row["explained_variance"] = obj.explained_variance(values.flatten(), returns.flatten())
            self.env_steps += int(steps)
            self.train_iterations += 1
        self.iteration += 1
        n_done = self._sum_over_processes(len(episodes))
        n_success = self._sum_over_processes(sum(e["success"] for e in episodes))
        sum_return = self._sum_over_processes(sum(e["return"] for e in episodes))
        row.update(
            iteration=self.iteration,
            env_steps=self.env_steps,
            seed_env_steps=self.seed_env_steps,
            episodes=int(n_done),
            success_rate=n_success / n_done if n_done else float("nan"),
            mean_return=sum_return / n_done if n_done else float("nan"),
            mean_chunk_reward=float(self.storage.rewards.mean()),
            target_buffer_size=len(self.target) if self.target is not None else 0,
            target_buffer_episodes=self.target.n_episodes_added if self.target is not None else 0,
            env_restarts=self.env_restarts,
            skipped_updates=self.skipped_updates,
            env_steps_per_s=steps / (time.perf_counter() - t0),
        )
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
            total=ft.total_env_steps, initial=min(self.env_steps, ft.total_env_steps), unit="step",
            desc="fine-tune", disable=not self.is_main, dynamic_ncols=True,
        )  # fmt: skip
        last_saved_iteration = self.iteration if self.cfg.resume else -1
        path = ckpt.last_checkpoint_dir(self.output_dir).resolve() if self.cfg.resume else None
        saved = self.cfg.resume
        if not self.cfg.resume and ft.eval_freq >= 0:
            # The pre-trained planner's success: the learning curve's starting point (iteration 0).
            if self.is_main:
                row0 = {"phase": "pretrained", "iteration": 0, "env_steps": 0, **self.evaluate()}
                self.metrics.append(row0)
            self.acc.wait_for_everyone()
        try:
            while self.env_steps < ft.total_env_steps:
                try:
                    row = self.iterate()
                except RolloutInterruptedError:
                    break
                done = self.env_steps >= ft.total_env_steps
                stop = self._sum_over_processes(float(self.stop_requested)) > 0
                train = row["phase"] == "train"
                due_eval = train and ft.eval_freq > 0 and self.train_iterations % ft.eval_freq == 0
                if due_eval or (done and ft.eval_freq >= 0):
                    if self.is_main:
                        row.update(self.evaluate())
                    self.acc.wait_for_everyone()
                if self.is_main:
                    self.metrics.append(row)
                    progress.update(min(self.env_steps, ft.total_env_steps) - progress.n)
                    postfix = {"success": f"{row['success_rate']:.2f}", "phase": row["phase"]}
                    if "eval_success_rate" in row:
                        postfix["eval"] = f"{row['eval_success_rate']:.2f}"
                    progress.set_postfix(postfix)
                    logger.info(
                        " ".join(
                            f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()
                        )
                    )
                due_save = train and ft.save_freq > 0 and self.train_iterations % ft.save_freq == 0
                if due_save or done or stop:
                    path, saved = self.save(), True
                    last_saved_iteration = self.iteration
                if stop:
                    self.stop_requested = True
                    break
            if self.stop_requested and last_saved_iteration != self.iteration:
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
