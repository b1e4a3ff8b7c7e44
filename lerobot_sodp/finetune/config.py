"""Configs of `lerobot-sodp-finetune`: the fine-tune hyperparameters (`--finetune.*`) and the pipeline around
them.

Every field has a one-line comment; defaults follow docs/method.md §3 and DPPO where the paper is silent
(**[ours]**).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

from lerobot import envs, policies  # noqa: F401  (registers LeRobot's env/policy choices for draccus)
from lerobot.configs import parser
from lerobot.configs.default import WandBConfig
from lerobot.configs.policies import PreTrainedConfig

from lerobot_sodp.compat import check_planner_fits_dataset
from lerobot_sodp.config_loading import load_policy_config
from lerobot_sodp.envs.base import task_suite
from lerobot_sodp.finetune.paths import last_checkpoint_dir, pretrained_dir
from lerobot_sodp.finetune.policies import policy_kind
from lerobot_sodp.finetune.precision import PRECISIONS
from lerobot_sodp.finetune.tasks import assign_tasks

OBJECTIVES = ("ppo", "bc_only")
ADVANTAGES = ("whiten", "gae")
REGULARISERS = ("bc", "none", "kl", "pretrain")
LOGPROB_ACTIONS = ("executed", "chunk")
LOGPROB_REDUCTIONS = ("mean", "sum")
REG_TIMINGS = ("joint", "after")

logger = logging.getLogger(__name__)


@dataclass
class PretrainDatasetConfig:
    # LeRobotDataset repo id of the pre-training data (used by --finetune.reg=pretrain only).
    repo_id: str = "local/pretrain"
    # Local root of that dataset (required for reg=pretrain: there is no network at run time).
    root: str | None = None


@dataclass
class FinetuneConfig:
    # ---- Rollouts
    # Parallel training envs per process (gymnasium vector env; each env runs whole action chunks). With
    # several tasks env i runs the (i mod n_tasks)-th task, so n_envs must be >= the number of tasks.
    n_envs: int = 8
    # Budget in environment steps, summed over processes: every env step of the run counts, the target-buffer
    # seeding rollouts included, so that runs with and without a target buffer interact with the env alike.
    total_env_steps: int = 150_000
    # Chunks per env per iteration; None = one full episode (ceil(episode_length / n_action_steps)).
    n_steps: int | None = None
    # Training episodes end at the first success, as evaluation's do. False (the default) runs them to the
    # time limit: Meta-World's dense reward stays positive after a success, so a return that stopped there
    # would pay succeeding less. An episode is a success if any of its steps is, either way.
    end_on_success: bool = False
    # Use gymnasium's AsyncVectorEnv (one worker process per env) instead of SyncVectorEnv.
    async_envs: bool = True
    # The async training envs run as this many groups, pipelined: the policy samples one group's chunks while
    # the others execute theirs (envs.split_calls.EnvGroups; 1 = step all envs at once).
    env_groups: int = 2
    # Seconds a vector-env call may take before the workers are declared hung and restarted.
    env_timeout_s: float = 120.0
    # How many times per run crashed/hung env workers are restarted before giving up.
    max_env_restarts: int = 5
    # Constant factor on the chunk reward (the sum of env rewards over its executed steps), applied after the
    # running scale: it sets the size of the critic's targets. No effect with advantage=whiten (it
    # standardises the reward).
    reward_scale: float = 1.0
    # Divide rewards by the running std of the discounted return (DPPO), so the critic's targets stay near
    # unit size whatever the env's reward scale.
    running_reward_scale: bool = True

    # ---- Denoising chain
    # DDIM steps of the chain that is sampled and fine-tuned (the checkpoint then runs this many at inference
    # too); fewer than pre-training used costs proportionally less in the rollout and the update (DPPO
    # fine-tunes 5). None = the planner's own num_inference_steps.
    ddim_steps: int | None = 5
    # DDIM eta of the stochastic sampler whose chain is fine-tuned (with a DDPM-scheduled DiffusionPolicy: the
    # factor on the DDPM posterior's std, 1 = the scheduler's own). None = the policy's own (SODP:
    # --policy.chain_eta), else DPPO's 1.0 (a LeRobot DiffusionPolicy, whose config has none).
    chain_eta: float | None = None
    # Floor of that sampler's per-denoising-step std (> 0: PPO needs the last step's log-prob). None = the
    # policy's own (SODP: --policy.chain_min_std), else DPPO's 0.1.
    chain_min_std: float | None = None
    # Precision of the denoiser's forward in the update: `bf16` autocast (weights, optimizer state, log-probs
    # and losses stay fp32), `fp32`, or `auto` = bf16 where the device multiplies bf16 natively (CUDA with
    # bf16; CPUs with AMX or AVX512-BF16), else fp32. The rollout's sampler and evaluation run fp32.
    precision: str = "auto"
    # The training sampler's standard-normal noise is clipped to [-noise_clip, noise_clip] at every step
    # (DPPO's guard against extreme samples and ratios); None = no clip.
    noise_clip: float | None = 3.0
    # Floor of each action dimension's log-density in the PPO ratio, old and new alike (DPPO's guard: one
    # far-off dimension cannot blow up a ratio); None = no floor.
    logprob_min: float | None = -5.0

    # ---- Objective
    # `ppo`: clipped surrogate over the denoising chain + regulariser; `bc_only`: the regulariser alone.
    objective: str = "ppo"
    # `gae`: GAE over chunks with a state critic (DPPO); `whiten`: the per-batch whitened chunk reward alone
    # (DDPO's one-step advantage: no return, no baseline).
    advantage: str = "gae"
    # Discount per chunk (gae, and the running reward scale).
    gamma: float = 0.99
    # GAE lambda.
    gae_lambda: float = 0.95
    # Hidden width of the state critic (gae only).
    critic_hidden_dim: int = 256
    # Learning rate of the critic (gae only; its own optimizer and gradient clip).
    critic_lr: float = 1e-3
    # First fine-tune iterations that train the critic only (the planner is not updated), so that the first
    # advantages come from a fitted baseline.
    critic_warmup_iterations: int = 2
    # PPO clip range of the per-denoising-step ratio at the last denoising step (measured against DPPO's
    # 0.01 at this budget: docs/decisions/0004-dppo-recipe.md).
    clip_eps: float = 0.05
    # Clip range at the noisiest fine-tuned step; the steps in between interpolate exponentially (DPPO:
    # early steps' ratios are sharp; with it PPO alone kept its learning curve best:
    # docs/decisions/0003-ppo-stability.md). None = clip_eps at every step.
    clip_eps_base: float | None = 0.01
    # Rate of that exponential interpolation.
    clip_eps_rate: float = 3.0
    # Advantage discount per denoising step: step i of K' (noisiest first) is weighted gamma^(K'-1-i) (DPPO).
    gamma_denoising: float = 0.99
    # Which actions of the chunk the PPO ratio is over: `executed` (the n_action_steps that run in the env,
    # as DPPO) or `chunk` (all horizon steps).
    logprob_actions: str = "executed"
    # PPO ratio from the log-prob `mean` over those dims (DPPO; clip_eps is then per dimension) or their
    # `sum` (the exact probability; the ratio is that many times sharper in log space).
    logprob_reduction: str = "mean"
    # Fine-tune only the last K' denoising steps; the earlier ones run a frozen pre-trained copy. None = all.
    # A PPO-only speed knob: with reg=bc the BC gains then reach only those K' steps (warned at start).
    ft_denoising_steps: int | None = None
    # Passes over each iteration's rollout batch (the update's cost is proportional to it:
    # docs/decisions/0001-fine-tune-compute-defaults.md).
    update_epochs: int = 5
    # (Chunk, fine-tuned denoising step) pairs per gradient step (DPPO's minibatches): the pairs of an
    # iteration are shuffled together and each minibatch is evaluated in one denoiser call.
    minibatch_size: int = 1250
    # Adam learning rate of the planner.
    lr: float = 1e-4
    # Epsilon of the planner's Adam (its step is lr * m / (sqrt(v) + eps)). At a small eps the first steps of
    # a fresh optimizer move every weight by about lr, whatever the size of its gradient (sign descent); a
    # larger eps scales the steps of weights with small gradients down, toward plain gradient steps
    # (eval/results/diffusion_reach/DIAGNOSIS.md, "The UNet, not the adapter, and Adam's epsilon").
    adam_eps: float = 1e-5
    # Gradient-norm clip, applied to the planner and to the critic apart (a large critic gradient must not
    # shrink the planner's step).
    max_grad_norm: float = 1.0
    # KL control: the update stops (this and the remaining epochs) at the first minibatch whose approx-KL to
    # the rollout's policy exceeds this, before its gradient step (None = never). A guard against the rare
    # large step: it binds in few iterations (docs/decisions/0003-ppo-stability.md).
    target_kl: float | None = 0.01

    # ---- Regulariser (SODP's contribution is `bc`)
    # `bc`: L_pre on the target buffer; `none`; `kl`: per-step Gaussian KL to the frozen pre-trained model;
    # `pretrain`: L_pre on the pre-training dataset.
    reg: str = "bc"
    # lambda, the weight of the regulariser (whichever --finetune.reg is: bc, kl or pretrain).
    reg_weight: float = 1.0
    # Deprecated alias of reg_weight (its name before the kl and pretrain regularisers shared it); still
    # read, with a warning. None = not given.
    bc_weight: float | None = None
    # `joint`: the regulariser is added to the PPO loss at every minibatch step (SODP's L_imp + lambda L_BC);
    # `after`: it takes as many steps of its own after the PPO epochs, so that it does not move the policy
    # inside PPO's trust region.
    reg_timing: str = "joint"
    # Chunks per regulariser batch (bc and pretrain); None = the chunks of a PPO minibatch (minibatch_size /
    # the number of fine-tuned denoising steps).
    reg_batch_size: int | None = None
    # Rollouts of the pre-trained planner per task that seed the target buffer (successful ones are kept);
    # 0 = none.
    n_init_episodes: int = 10
    # While a task's target buffer is still empty after n_init_episodes (> 0), seeding goes on until every
    # task's holds a success or this many seeding episodes per task have run.
    max_init_episodes: int = 40
    # A successful episode joins the target buffer up to its first successful chunk (what led to the
    # success), instead of whole (full-length training episodes go on after a success).
    target_until_success: bool = False
    # Capacity of the target buffer in (observation window, chunk) pairs, FIFO, per task (a multi-task run
    # keeps one buffer per task and samples them evenly).
    target_size: int = 50_000
    # Pre-training dataset for reg=pretrain.
    pretrain_dataset: PretrainDatasetConfig = field(default_factory=PretrainDatasetConfig)

    # ---- Evaluation, checkpoints, logging
    # Evaluate with deterministic DDIM every this many iterations (0 = only at the end; -1 = never).
    eval_freq: int = 10
    # Evaluation episodes per task (on separate envs, fixed seeds) of the evaluations during the run.
    n_eval_episodes: int = 10
    # Episodes per task of the run's final evaluation, as many as the README's lerobot-eval runs, so that the
    # two agree within noise on the same checkpoint (None = n_eval_episodes).
    final_eval_episodes: int | None = 50
    # Parallel evaluation envs per task; None = min(n_envs // n_tasks, n_eval_episodes), at least 1.
    n_eval_envs: int | None = None
    # Save a checkpoint every this many iterations (0 = only at the end).
    save_freq: int = 10
    # torch intra-op threads of the learner (None = torch's default).
    torch_threads: int | None = None
    # Threads of the update phase only (None = torch_threads): the env workers are idle then, so a run that
    # has the machine to itself can give the update every core (eval/bench_finetune.py).
    update_threads: int | None = None

    def __post_init__(self) -> None:
        self._take_deprecated_aliases()
        self._check_choices()
        self._check_ranges()

    def _take_deprecated_aliases(self) -> None:
        """--finetune.bc_weight sets reg_weight (once: the alias is cleared, so a saved config holds
        reg_weight alone)."""
        if self.bc_weight is None:
            return
        default = FinetuneConfig.__dataclass_fields__["reg_weight"].default
        if self.reg_weight not in (default, self.bc_weight):
            raise ValueError(
                f"--finetune.bc_weight={self.bc_weight} and --finetune.reg_weight={self.reg_weight} "
                "disagree; give reg_weight only (bc_weight is its deprecated alias)."
            )
        logger.warning(
            "--finetune.bc_weight is deprecated: it is --finetune.reg_weight (it weights every "
            f"regulariser); reg_weight={self.bc_weight} is used."
        )
        self.reg_weight, self.bc_weight = self.bc_weight, None

    def _check_choices(self) -> None:
        for name, choices in (
            ("objective", OBJECTIVES),
            ("advantage", ADVANTAGES),
            ("logprob_reduction", LOGPROB_REDUCTIONS),
            ("logprob_actions", LOGPROB_ACTIONS),
            ("reg_timing", REG_TIMINGS),
            ("reg", REGULARISERS),
            ("precision", PRECISIONS),
        ):
            if getattr(self, name) not in choices:
                raise ValueError(f"--finetune.{name} must be one of {choices}, got '{getattr(self, name)}'.")
        if self.objective == "bc_only" and (self.reg == "none" or self.reg_weight == 0.0):
            raise ValueError(
                "Nothing to optimise: --finetune.objective=bc_only needs a regulariser with reg_weight > 0."
            )
        if self.reg == "pretrain" and not self.pretrain_dataset.root:
            raise ValueError(
                "--finetune.reg=pretrain needs --finetune.pretrain_dataset.root=<LeRobotDataset root>."
            )

    def _check_ranges(self) -> None:
        for name in (
            "n_envs",
            "env_groups",
            "total_env_steps",
            "update_epochs",
            "minibatch_size",
            "target_size",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"--finetune.{name} must be >= 1, got {getattr(self, name)}.")
        for name in ("n_init_episodes", "critic_warmup_iterations"):
            if getattr(self, name) < 0:
                raise ValueError(f"--finetune.{name} must be >= 0, got {getattr(self, name)}.")
        if self.max_init_episodes < self.n_init_episodes:
            raise ValueError(
                f"--finetune.max_init_episodes ({self.max_init_episodes}) must be >= n_init_episodes "
                f"({self.n_init_episodes})."
            )
        for name in ("clip_eps", "clip_eps_base"):
            value = getattr(self, name)
            if value is not None and not 0.0 < value < 1.0:
                raise ValueError(f"--finetune.{name} must be in (0, 1), got {value}.")
        for name in ("gamma", "gae_lambda", "gamma_denoising"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"--finetune.{name} must be in [0, 1], got {getattr(self, name)}.")
        for name in ("ft_denoising_steps", "ddim_steps"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"--finetune.{name} must be >= 1, got {value}.")
        if self.adam_eps <= 0:
            raise ValueError(f"--finetune.adam_eps must be > 0, got {self.adam_eps}.")
        for name in ("noise_clip", "target_kl"):
            value = getattr(self, name)
            if value is not None and value <= 0:
                raise ValueError(f"--finetune.{name} must be > 0 (or None), got {value}.")
        for name in ("chain_eta", "chain_min_std"):
            value = getattr(self, name)
            if value is not None and value < 0:
                raise ValueError(f"--finetune.{name} must be >= 0 (or None), got {value}.")

    @property
    def uses_ppo(self) -> bool:
        return self.objective == "ppo"

    @property
    def uses_target_buffer(self) -> bool:
        return self.reg == "bc"

    @property
    def uses_critic(self) -> bool:
        return self.uses_ppo and self.advantage == "gae"


def partial_chain_bc_warning(ft: FinetuneConfig, num_inference_steps: int) -> str | None:
    """BC trains the fine-tuned copy at every noise level, but with K' < all steps the frozen planner still
    runs the first ones: most of what BC learns never reaches the actions (measured:
    docs/decisions/0005-ft-denoising-steps.md)."""
    k = ft.ft_denoising_steps
    if ft.reg == "bc" and k is not None and k < num_inference_steps:
        return (
            f"--finetune.reg=bc with --finetune.ft_denoising_steps={k} of {num_inference_steps}: the "
            f"frozen planner runs the first {num_inference_steps - k} denoising steps, so the BC regulariser "
            "reaches only the last ones and learns much less (docs/decisions/0005-ft-denoising-steps.md). "
            "Leave ft_denoising_steps unset for SODP."
        )
    return None


def resolve_policy_path(path_or_repo: str) -> Path:
    """A local folder as is; otherwise a Hub model id, fetched with snapshot_download (offline: the cache)."""
    local = Path(path_or_repo).expanduser()
    if local.is_dir():
        return local
    from huggingface_hub import snapshot_download

    try:
        return Path(
            snapshot_download(repo_id=path_or_repo, allow_patterns=["*.json", "*.safetensors", "*.md"])
        )
    except Exception as e:  # noqa: BLE001 - re-raised with the two places we looked
        raise FileNotFoundError(
            f"--policy.path='{path_or_repo}' is neither a local folder nor a Hub model id available here "
            f"(online or in the huggingface_hub cache): {e}"
        ) from e


@dataclass
class FinetunePipelineConfig:
    # Env to fine-tune on (any registered EnvConfig: metaworld_state, adroit, ...). Several tasks
    # (`--env.task=a,b` or `mt10`) fine-tune one planner on all of them at once.
    env: envs.EnvConfig
    # The pre-trained SODP policy: set with --policy.path=<folder or Hub id> (plus --policy.* overrides).
    policy: PreTrainedConfig | None = None
    # Fine-tune hyperparameters.
    finetune: FinetuneConfig = field(default_factory=FinetuneConfig)
    # Run folder (checkpoints/, metrics.csv, learning_curve.png); must not exist unless --resume=true.
    output_dir: Path | None = None
    # Seed of envs, sampling and minibatches (each process adds its rank).
    seed: int = 1000
    # Continue from <output_dir>/checkpoints/last (optimizer, RNG, buffers, critic restored).
    resume: bool = False
    # Push the final checkpoint (with processors and a model card) to the Hub as --repo_id.
    push_to_hub: bool = False
    # Hub model id for --push_to_hub.
    repo_id: str | None = None
    # Create the Hub repo private.
    private: bool = False
    # Live logging through LeRobot's wandb logger, as lerobot-train: --wandb.enable=true, --wandb.project,
    # --wandb.mode=online|offline|disabled. Every metrics.csv column, an evaluation video, the checkpoints.
    wandb: WandBConfig = field(default_factory=WandBConfig)
    # The wandb run's name (None: wandb picks one).
    job_name: str | None = None

    def __post_init__(self) -> None:
        policy_path = parser.get_path_arg("policy")
        if policy_path:
            cli_overrides = parser.get_cli_overrides("policy") or []
            local = resolve_policy_path(policy_path)
            self.policy = load_policy_config(local, cli_overrides)
            self.policy.pretrained_path = local
        elif self.resume and self.output_dir is not None:
            last = pretrained_dir(last_checkpoint_dir(Path(self.output_dir)))
            if last.is_dir():
                cli_overrides = parser.get_cli_overrides("policy") or []
                self.policy = load_policy_config(last, cli_overrides)
                self.policy.pretrained_path = last

    def validate(self) -> None:
        """Refuse a config that cannot run (the run folder is `checkpoint.resume_point`'s to judge)."""
        if self.policy is None or getattr(self.policy, "pretrained_path", None) is None:
            raise ValueError("Give the pre-trained policy with --policy.path=<checkpoint folder or Hub id>.")
        tasks = task_suite(self.env).task_names()  # an unknown task name fails here
        if len(set(tasks)) != len(tasks):
            raise ValueError(f"--env.task names a task more than once: {tasks}")
        assign_tasks(tasks, self.finetune.n_envs)  # every task needs an env
        kind = policy_kind(self.policy)
        ddim, train_steps = self.finetune.ddim_steps, self.policy.num_train_timesteps
        if ddim is not None and not 1 <= ddim <= train_steps:
            raise ValueError(
                f"--finetune.ddim_steps must be in [1, num_train_timesteps={train_steps}] of the planner, "
                f"got {ddim}."
            )
        steps = self.chain_steps
        k_ft = self.finetune.ft_denoising_steps
        if k_ft is not None and k_ft > steps:
            raise ValueError(
                f"--finetune.ft_denoising_steps={k_ft} exceeds the chain's {steps} DDIM steps "
                "(--finetune.ddim_steps, or the planner's num_inference_steps)."
            )
        if self.output_dir is None:
            raise ValueError("Give --output_dir=<run folder>.")
        kind.validate(self)
        if self.finetune.reg == "pretrain":
            from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

            from lerobot_sodp.data.local import require_local_dataset

            spec = self.finetune.pretrain_dataset
            require_local_dataset(spec.root, spec.repo_id, "--finetune.pretrain_dataset.root")
            meta = LeRobotDatasetMetadata(spec.repo_id, root=spec.root)
            check_planner_fits_dataset(
                self.policy, meta.features, f"--finetune.pretrain_dataset.root={spec.root}",
                wanted=kind.features(self.policy),
            )  # fmt: skip
        if self.push_to_hub and not self.repo_id:
            raise ValueError("--push_to_hub=true needs --repo_id=<user>/<model>.")
        warning = partial_chain_bc_warning(self.finetune, steps)
        if warning:
            logger.warning(warning)

    @property
    def chain_steps(self) -> int:
        """DDIM steps of the fine-tuned chain: --finetune.ddim_steps, else the planner's own."""
        return self.finetune.ddim_steps or self.policy.num_inference_steps or self.policy.num_train_timesteps

    @classmethod
    def __get_path_fields__(cls) -> list[str]:
        return ["policy"]
