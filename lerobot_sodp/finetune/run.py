"""The run record of a fine-tune: everything the loop reads and writes, built once by `build_run`.

The record owns the run's parts; the phases (`rollout`, `advantages`, `update`, `evaluation`,
`checkpoint`) are functions over the parts they are given, and `trainer.py` hands them over, so what a phase
reads and writes is in its signature.
"""

from __future__ import annotations

import contextlib
import copy
import functools
import logging
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import torch
from lerobot.policies.factory import make_pre_post_processors

from lerobot_sodp.constants import ACTION
from lerobot_sodp.envs.base import TaskSuite, task_suite
from lerobot_sodp.envs.chunk_env import make_chunk_vector_env
from lerobot_sodp.envs.split_calls import EnvGroups, SplitVectorEnv
from lerobot_sodp.finetune import checkpoint
from lerobot_sodp.finetune import objectives as obj
from lerobot_sodp.finetune.advantages import TaskReturnScalers
from lerobot_sodp.finetune.buffers import TaskTargetBuffers
from lerobot_sodp.finetune.chain import FineTunedChain
from lerobot_sodp.finetune.config import FinetuneConfig, FinetunePipelineConfig
from lerobot_sodp.finetune.counters import RunCounters
from lerobot_sodp.finetune.distributed import Processes
from lerobot_sodp.finetune.metrics import MetricsLog, per_task_metric_columns
from lerobot_sodp.finetune.paths import METRICS_CSV, pretrained_dir
from lerobot_sodp.finetune.policies import FinetunePolicy, policy_kind
from lerobot_sodp.finetune.precision import resolve_precision
from lerobot_sodp.finetune.storage import RolloutStorage
from lerobot_sodp.finetune.tasks import assign_tasks, envs_by_task
from lerobot_sodp.finetune.update import Learner
from lerobot_sodp.policy_inputs import ObservationAdapter

logger = logging.getLogger(__name__)


@dataclass(eq=False)
class FinetuneRun:
    cfg: FinetunePipelineConfig  # the run's own copy (policy device and chain steps resolved)
    ft: FinetuneConfig
    env_cfg: TaskSuite
    procs: Processes
    device: torch.device
    output_dir: Path
    resumed_from: Path | None  # the checkpoint this run continued from; None: started from the planner
    # ---- policy and the fine-tuned chain
    policy: torch.nn.Module
    parts: FinetunePolicy  # the policy's denoiser, sampler and keys (`finetune/policies.py`)
    preprocessor: Callable
    postprocessor: Callable
    adapter: ObservationAdapter
    chain: FineTunedChain
    precision: str
    obs_shapes: dict[str, tuple[int, ...]]  # each observation key's window shape (T_o, ...)
    # ---- tasks: env i of the rollout runs env_tasks[i]
    tasks: list[str]
    env_tasks: list[str]
    task_envs: dict[str, torch.Tensor]  # task -> the env indices (rollout columns) that run it
    # ---- optimisation: parameters, optimizers, critic, the PPO constants (`update.Learner`)
    learner: Learner
    return_scaler: TaskReturnScalers | None
    target: TaskTargetBuffers | None
    reg_batch_size: int
    pretrain_batches: Iterator | None
    # ---- envs and storage
    n_steps: int
    make_train_envs: Callable[[], EnvGroups]
    make_env: Callable[[list[str]], object]
    train_env: EnvGroups
    storage: RolloutStorage
    eval_env: SplitVectorEnv | None = None
    eval_env_tasks: list[str] | None = None
    # ---- where the run stands
    counters: RunCounters = field(default_factory=RunCounters)
    metrics: MetricsLog | None = None
    stop_requested: bool = False

    def close(self) -> None:
        for env in (self.train_env, self.eval_env):
            if env is not None:
                with contextlib.suppress(Exception):  # closing dead workers must not mask the real error
                    env.close()


def build_run(cfg: FinetunePipelineConfig, procs: Processes, resumed_from: Path | None) -> FinetuneRun:
    """Policy, chain, critic, optimizers, buffers, scalers, envs, storage and counters of a run, restored
    from `resumed_from` (`checkpoint.check_start`'s answer: the checkpoint to continue, or None).

    `cfg` is left as it is (the run holds a copy); the process-wide settings (threads, seeds) are the
    caller's (`finetune.process.configure_process`)."""
    procs.barrier()  # every process judged the output folder before anyone writes to it
    cfg = run_config(cfg, procs.device)
    ft, device = cfg.finetune, procs.device
    load_from = pretrained_dir(resumed_from) if resumed_from else Path(cfg.policy.pretrained_path)
    parts, preprocessor, postprocessor, chain = _load_policy(cfg, load_from, resumed_from is not None, device)
    pcfg = parts.policy.config
    obs_keys = parts.observation_keys
    obs_shapes = {k: (pcfg.n_obs_steps, *pcfg.input_features[k].shape) for k in obs_keys}
    suite = task_suite(cfg.env)
    tasks = suite.task_names()
    env_tasks = assign_tasks(tasks, ft.n_envs)  # env i runs env_tasks[i] (round-robin)
    learner = _learner(cfg, parts, chain, obs_shapes, procs)
    # Chunks per regulariser batch: by default as many as a PPO minibatch's pairs come from.
    reg_batch_size = ft.reg_batch_size or max(1, ft.minibatch_size // len(chain.ft_indices))
    make_env = functools.partial(_make_env, suite, pcfg, ft.async_envs)
    make_train_envs = functools.partial(_make_train_envs, make_env, env_tasks, ft)
    n_steps = ft.n_steps or math.ceil(suite.episode_length / pcfg.n_action_steps)
    chain_shape = (chain.num_steps + 1, *parts.denoiser.chunk_shape)
    train_env = make_train_envs()
    run = FinetuneRun(
        cfg=cfg, ft=ft, env_cfg=suite, procs=procs, device=device, output_dir=Path(cfg.output_dir),
        resumed_from=resumed_from, policy=parts.policy, parts=parts, preprocessor=preprocessor,
        postprocessor=postprocessor, adapter=ObservationAdapter(preprocessor, obs_keys), chain=chain,
        precision=chain.precision, obs_shapes=obs_shapes, tasks=tasks, env_tasks=env_tasks,
        task_envs=envs_by_task(env_tasks), learner=learner,
        return_scaler=TaskReturnScalers(tasks, ft.gamma) if ft.running_reward_scale else None,
        target=(
            TaskTargetBuffers(tasks, ft.target_size, obs_shapes, chain_shape[1:]) if ft.uses_target_buffer
            else None
        ),
        reg_batch_size=reg_batch_size,
        pretrain_batches=(
            _pretrain_batches(ft, pcfg, cfg.seed + procs.rank, preprocessor, obs_keys, reg_batch_size)
            if ft.reg == "pretrain" else None
        ),
        n_steps=n_steps, make_train_envs=make_train_envs, make_env=make_env, train_env=train_env,
        storage=RolloutStorage.allocate(n_steps, ft.n_envs, obs_shapes, chain_shape, len(chain.ft_indices)),
    )  # fmt: skip
    try:
        _resume_and_log(run)
    except BaseException:
        run.close()
        raise
    return run


def run_config(cfg: FinetunePipelineConfig, device: torch.device) -> FinetunePipelineConfig:
    """The run's copy of `cfg`: the policy on `device`, sampling the fine-tuned chain's steps (what is
    sampled, fine-tuned and saved). The caller's config is not touched."""
    policy = copy.deepcopy(cfg.policy)
    policy.device = device.type
    own_steps = policy.num_inference_steps
    policy.num_inference_steps = cfg.chain_steps
    run_cfg = copy.copy(cfg)  # no __post_init__: the policy is not looked up again
    run_cfg.policy = policy
    logger.info(f"chain of {run_cfg.chain_steps} DDIM steps (the planner's own: {own_steps})")
    return run_cfg


def _load_policy(cfg: FinetunePipelineConfig, load_from: Path, resumed: bool, device: torch.device):
    """The policy's parts, its processors and the fine-tuned chain (with its frozen pre-trained copy)."""
    ft = cfg.finetune
    precision = resolve_precision(ft.precision, device)
    logger.info(f"denoiser precision {precision} in the update, fp32 in the rollout and evaluation")
    parts = policy_kind(cfg.policy).load(cfg, load_from, resumed, device)
    parts.policy.eval()
    preprocessor, postprocessor = make_pre_post_processors(
        parts.policy.config,
        pretrained_path=str(load_from),
        preprocessor_overrides={"device_processor": {"device": device.type}},
    )
    chain = FineTunedChain(
        parts.denoiser,
        ft.ft_denoising_steps,
        log_prob_mask=_log_prob_mask(ft, parts.policy.config, parts.sampler.executed, device),
        noise_clip=ft.noise_clip,
        log_prob_clamp=(ft.logprob_min, None) if ft.logprob_min is not None else None,
        precision=precision,
        sampler=parts.sampler,
    )
    return parts, preprocessor, postprocessor, chain


def _learner(
    cfg: FinetunePipelineConfig,
    parts: FinetunePolicy,
    chain: FineTunedChain,
    obs_shapes: dict[str, tuple[int, ...]],
    procs: Processes,
) -> Learner:
    """Planner and critic parameters with their own optimizers, and the PPO objective's constants per
    fine-tuned denoising step."""
    ft, device = cfg.finetune, procs.device
    planner_params = list(parts.denoiser.parameters())
    optimizers = {"planner": torch.optim.Adam(planner_params, lr=ft.lr, eps=ft.adam_eps)}
    critic, critic_params = None, []
    if ft.uses_critic:
        if not parts.critic_keys:
            raise ValueError("--finetune.advantage=gae needs a state observation for the critic")
        in_dim = sum(math.prod(obs_shapes[k]) for k in parts.critic_keys)
        with torch.random.fork_rng(devices=[]):  # the same initial critic on every process
            torch.manual_seed(cfg.seed)
            critic = obj.StateCritic(in_dim, ft.critic_hidden_dim).to(device)
        critic_params = list(critic.parameters())
        optimizers["critic"] = torch.optim.Adam(critic_params, lr=ft.critic_lr, eps=1e-5)
    n_ft = len(chain.ft_indices)
    base = ft.clip_eps if ft.clip_eps_base is None else ft.clip_eps_base
    return Learner(
        procs=procs,
        device=device,
        planner_params=planner_params,
        critic=critic,
        critic_params=critic_params,
        critic_keys=list(parts.critic_keys),
        optimizers=optimizers,
        clip_eps=obj.denoising_clip_schedule(n_ft, ft.clip_eps, base, ft.clip_eps_rate).to(device),
        step_weights=obj.denoising_discount(n_ft, ft.gamma_denoising).to(device),
        log_prob_scale=1.0 / chain.log_prob_dims if ft.logprob_reduction == "mean" else 1.0,
    )


def _resume_and_log(run: FinetuneRun) -> None:
    """On resume, the checkpoint's training state into the run; then metrics.csv (main process)."""
    resumed = run.resumed_from is not None
    if resumed:
        learner = run.learner
        run.counters = checkpoint.restore_state(
            run.resumed_from, run.procs.rank, learner.optimizers, run.chain.frozen, learner.critic,
            run.target, run.return_scaler,
        )  # fmt: skip
    if run.procs.is_main:
        run.metrics = MetricsLog(
            run.output_dir / METRICS_CSV,
            resume_iteration=run.counters.iteration if resumed else None,
            extra_columns=per_task_metric_columns(run.tasks),
        )


def _log_prob_mask(ft: FinetuneConfig, pcfg, executed: slice, device: torch.device) -> torch.Tensor | None:
    """(H, 1): 1 on the chunk's executed steps (`logprob_actions=executed`); None = the whole chunk."""
    if ft.logprob_actions == "chunk":
        return None
    mask = torch.zeros(pcfg.horizon, 1)
    mask[executed] = 1.0
    return mask.to(device)


def _make_env(env_cfg: TaskSuite, pcfg, use_async: bool, tasks: list[str],
              terminate_on_success: bool | None = None):  # fmt: skip
    """A vector env whose env i runs tasks[i]. `terminate_on_success`: None keeps the env config's choice
    (evaluation)."""
    factories = [
        functools.partial(env_cfg.make_single_env, task, terminate_on_success=terminate_on_success)
        for task in tasks
    ]
    return make_chunk_vector_env(
        factories, pcfg.n_obs_steps, pcfg.n_action_steps, use_async, preload=env_cfg.worker_modules
    )


def _make_train_envs(make_env: Callable, env_tasks: list[str], ft: FinetuneConfig) -> EnvGroups:
    def make_group(envs: range):
        return make_env([env_tasks[i] for i in envs], terminate_on_success=ft.end_on_success)

    return EnvGroups(make_group, ft.n_envs, ft.env_groups if ft.async_envs else 1)


def _pretrain_batches(ft: FinetuneConfig, pcfg, seed: int, preprocessor, obs_keys: list[str],
                      batch_size: int) -> Iterator:  # fmt: skip
    """reg=pretrain's batches: the pre-training loss's windows, gathered a batch at a time in memory."""
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.factory import resolve_delta_timestamps

    from lerobot_sodp.data.loading.dataset import make_pretrain_dataset

    spec = ft.pretrain_dataset
    meta = LeRobotDatasetMetadata(spec.repo_id, root=spec.root)
    dataset = make_pretrain_dataset(
        spec.repo_id, root=spec.root, delta_timestamps=resolve_delta_timestamps(pcfg, meta)
    )
    generator = torch.Generator().manual_seed(seed)
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=True, generator=generator)
    while True:
        for batch in loader:
            out = preprocessor({k: batch[k] for k in [*obs_keys, ACTION]})
            yield {k: out[k] for k in obs_keys}, out[ACTION]
