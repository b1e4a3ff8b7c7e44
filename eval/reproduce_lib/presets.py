"""Budgets of `python -m eval.reproduce`: one frozen dataclass per preset, selected with `--preset=NAME`.

A preset fixes everything that changes the numbers (tasks, data, steps, seeds, episodes), so a report is
reproducible from its preset name alone; the step cache keys (folder names) are derived from these values.
"""

from __future__ import annotations

from dataclasses import dataclass

from lerobot_sodp.constants import METAWORLD_MAX_EPISODE_STEPS
from lerobot_sodp.envs.metaworld_config import MT10_TASKS

MT10 = MT10_TASKS
# Meta-World's episode limit: one fine-tune iteration is n_envs * 500 env steps
EPISODE_LENGTH = METAWORLD_MAX_EPISODE_STEPS

# Fine-tune variants of the main table: name -> (reg, objective). Lambda variants are `bc_lam<x>`. The first
# three are the core comparison (SODP vs BC-only vs PPO alone) and run on every seed first.
VARIANTS: dict[str, tuple[str, str]] = {
    "bc": ("bc", "ppo"),  # SODP
    "none": ("none", "ppo"),  # PPO only (DPPO)
    "bc_only": ("bc", "bc_only"),  # BC on the target buffer, no PPO term
    "kl": ("kl", "ppo"),  # KL to the frozen pre-trained planner
    "pretrain": ("pretrain", "ppo"),  # keep the pre-training loss on the pre-training data
}
CORE_VARIANTS = ("bc", "none", "bc_only")
# The data selections of every preset (--select of lerobot-sodp-convert): the planner pre-trains on the first
# half of each SAC buffer (sub-optimal); the last half is the near-optimal data of the quality table.
MAIN_SELECT = "first:0.5"
NEAR_OPTIMAL = "last:0.5"


@dataclass(frozen=True)
class Preset:
    """Every budget of one reproduction run."""

    name: str
    # Tasks of the multi-task pre-training set (SAC is trained on each to make its data).
    pretrain_tasks: tuple[str, ...]
    # Tasks fine-tuned on (each must be in pretrain_tasks).
    finetune_tasks: tuple[str, ...]
    # SAC environment steps per task for the data (the whole replay buffer is converted in halves).
    sac_steps: int
    # lerobot-train steps of the multi-task planner (and of the data-quality planners).
    pretrain_steps: int
    # lerobot-train steps of each single-task planner.
    single_task_steps: int
    # Fine-tune iterations per run; one iteration = n_envs * 500 env steps (see ft_env_steps).
    ft_iterations: int
    # Seeds of every fine-tune run and of the SAC-from-scratch baseline.
    seeds: tuple[int, ...] = (0, 1)
    # Seeds of the SAC-from-scratch baseline only (None = seeds).
    sac_baseline_seeds: tuple[int, ...] | None = None
    # SAC-from-scratch env steps (None = the fine-tune budget, ft_env_steps); sac_steps makes the data runs
    # themselves, evaluated at the end of their budget, the SAC row.
    sac_baseline_steps: int | None = None
    # Seeds of the other fine-tunes (kl, pretrain, SODP from the single-task planners); None = seeds.
    ablation_seeds: tuple[int, ...] | None = None
    # Fine-tune variants of the main table (keys of VARIANTS).
    variants: tuple[str, ...] = tuple(VARIANTS)
    # Pre-train a single-task planner per fine-tune task (the main table's single-task rows).
    single_task_planners: bool = True
    # Also fine-tune (reg=bc) each single-task planner on its task: multi- vs single-task after fine-tuning.
    single_task_finetune: bool = True
    # Seed of the SAC runs that make the data (a baseline run with the same seed and budget is the same run).
    collect_seed: int = 0
    # Extra flags of every SAC run (backend, update ratio, checkpoints, learning curve); empty keeps the
    # commands, so the cached steps, of the presets that predate them.
    sac_args: tuple[str, ...] = ()
    # Env steps at which each data run's own learning curve (`--sac.eval_every` in sac_args) gives a SAC row:
    # SAC at a fine-tune's online budget without a run of its own.
    sac_curve_rows: tuple[int, ...] = ()
    # Goals the report checks, (goal, threshold): "first_half_successes" (tasks whose pre-training half holds
    # a success, at least), "<method>_mean" (a main-table row's mean success in %, at least).
    goals: tuple[tuple[str, float], ...] = ()
    # The pre-training command: lerobot-sodp-train (lerobot-train with the in-memory data path, the same
    # weights for the same seed) or lerobot-train itself.
    train_command: str = "lerobot-sodp-train"
    # lerobot-train preset, batch size and data-loading workers.
    config_path: str = "policies/sodp_metaworld_state.json"
    batch_size: int = 64
    num_workers: int = 2
    # Parallel training envs per fine-tune run.
    n_envs: int = 8
    # Deterministic evaluation inside fine-tuning: episodes, and every how many iterations (learning curves).
    ft_eval_episodes: int = 10
    ft_eval_freq: int = 2
    # Rollouts of the pre-trained planner that seed the target buffer (None = the fine-tuner's default, 10).
    ft_n_init_episodes: int | None = None
    # DDIM steps of the fine-tuned chain (--finetune.ddim_steps); the pre-trained planner is also scored at
    # this step count, to show what fewer steps cost before any update. None = the planner's own.
    ft_ddim_steps: int | None = 5
    # lerobot-eval episodes per (checkpoint, task), run as one batch; also the SAC evaluator's episodes.
    eval_episodes: int = 20
    # First evaluation seed (lerobot-eval --seed; the SAC evaluator resets episode i with eval_seed + i).
    eval_seed: int = 100_000
    # Torch device of lerobot-train, lerobot-sodp-finetune and lerobot-eval.
    device: str = "cpu"
    # OMP/MKL threads of every subprocess (None = leave unset).
    omp_threads: int | None = 1
    # Learner threads of each fine-tune run.
    torch_threads: int = 1
    # How many one-core steps run at once; a lerobot-train step takes train_slots of them.
    parallel: int = 2
    train_slots: int = 2
    # Seeds of the multi-task fine-tuner (the `multitask` table; None = seeds).
    multitask_seeds: tuple[int, ...] | None = None
    # Fine-tune tasks whose SODP runs the `forgetting` table evaluates on every other task (None = all).
    forgetting_tasks: tuple[str, ...] | None = None
    # Variants whose runs the `forgetting` table evaluates (None = all of the main table's).
    forgetting_variants: tuple[str, ...] | None = None
    # Seeds whose runs the `forgetting` table evaluates (None = all of the main table's).
    forgetting_seeds: tuple[int, ...] | None = None
    # Extra tables: data-quality selections (beside first:0.5 and last:0.5), lambda values, unseen tasks.
    quality_selections: tuple[str, ...] = ("first:0.1", "first:0.2")
    lambdas: tuple[float, ...] = (0.1, 0.5, 1.0, 3.0)
    lambda_task: str | None = None  # None = finetune_tasks[0]
    transfer_tasks: tuple[str, ...] = ("drawer-open-v3", "plate-slide-side-v3")
    # Adroit table (point clouds, SODP vs the pre-trained planner): tasks, SAC steps per task (the first 30%
    # of the buffer is the pre-training data), lerobot-train steps, fine-tune env steps per run.
    adroit_tasks: tuple[str, ...] = ("door", "hammer", "pen")
    adroit_sac_steps: int = 30_000
    adroit_pretrain_steps: int = 3000
    adroit_ft_env_steps: int = 24_000
    # Commit the multi-task pre-training dataset to the ledger beside its planner (False where it is too big
    # for a repository: a fresh machine then rebuilds it from the SAC buffers, if it has them).
    commit_pretrain_data: bool = True
    # Extra flags passed to every lerobot-sodp-finetune / lerobot-train run.
    extra_finetune_args: tuple[str, ...] = ()
    extra_train_args: tuple[str, ...] = ()
    # Pre-training checkpoints every this many steps, and an interrupted pre-training step continues from
    # its last one (lerobot-train --resume=true) when the runner is started again; None = one checkpoint at
    # the end and a restart from zero (the commands, so the cached steps, of the presets that predate it).
    pretrain_save_every: int | None = None

    def __post_init__(self) -> None:
        missing = [t for t in self.finetune_tasks if t not in self.pretrain_tasks]
        if missing:
            raise ValueError(f"preset {self.name}: fine-tune tasks {missing} are not in pretrain_tasks")
        unknown = [v for v in self.variants if v not in VARIANTS]
        if unknown:
            raise ValueError(f"preset {self.name}: unknown variants {unknown}; known: {sorted(VARIANTS)}")
        strays = [t for t in self.forgetting_tasks or () if t not in self.finetune_tasks]
        if strays:
            raise ValueError(f"preset {self.name}: forgetting tasks {strays} are not in finetune_tasks")
        if self.single_task_finetune and not self.single_task_planners:
            raise ValueError(f"preset {self.name}: single_task_finetune needs single_task_planners")
        seen = [t for t in self.transfer_tasks if t in self.pretrain_tasks]
        if seen:
            raise ValueError(f"preset {self.name}: transfer tasks {seen} are pre-training tasks (not unseen)")

    @property
    def ft_env_steps(self) -> int:
        """Nominal fine-tune budget in env steps; also the SAC-from-scratch baseline's budget."""
        return self.ft_iterations * self.n_envs * EPISODE_LENGTH

    @property
    def ft_total_env_steps_flag(self) -> int:
        """--finetune.total_env_steps: the budget less 1/8 iteration, so that exactly ft_iterations run.

        The fine-tuner stops at the first iteration whose cumulative env steps reach the flag, and an
        iteration counts a few steps fewer than n_envs * 500 when episodes end mid-chunk on success; with the
        plain budget one extra iteration would run."""
        return self.ft_env_steps - self.n_envs * EPISODE_LENGTH // 8

    @property
    def baseline_sac_steps(self) -> int:
        """Env steps of each SAC-from-scratch run."""
        return self.ft_env_steps if self.sac_baseline_steps is None else self.sac_baseline_steps

    @property
    def baseline_seeds(self) -> tuple[int, ...]:
        return self.seeds if self.sac_baseline_seeds is None else self.sac_baseline_seeds

    def seeds_of(self, variant: str) -> tuple[int, ...]:
        """The seeds a main-table variant runs (`single_bc`: SODP from the single-task planners)."""
        if variant in CORE_VARIANTS or self.ablation_seeds is None:
            return self.seeds
        return self.ablation_seeds

    @property
    def lambda_on(self) -> str:
        return self.lambda_task or self.finetune_tasks[0]


@dataclass(frozen=True)
class Smoke(Preset):
    """Validates the whole pipeline in a few minutes on 2 cores: 2 tasks, 1 fine-tune task, 1 seed, 2 variants
    (bc: the target-buffer path; pretrain: the pre-training-data path), 2000 SAC steps per task (4 episodes,
    two per half; also the SAC baseline's budget, so the baseline is the data run), 100 pre-training steps,
    2 fine-tune iterations of 2 envs (2000 env steps), 2 evaluation episodes. The numbers mean nothing; every
    code path runs."""

    name: str = "smoke"
    pretrain_tasks: tuple[str, ...] = ("reach-v3", "drawer-close-v3")
    finetune_tasks: tuple[str, ...] = ("reach-v3",)
    sac_steps: int = 2000
    pretrain_steps: int = 100
    single_task_steps: int = 100
    ft_iterations: int = 2
    seeds: tuple[int, ...] = (0,)
    variants: tuple[str, ...] = ("bc", "pretrain")
    n_envs: int = 2
    ft_eval_episodes: int = 2
    ft_eval_freq: int = 1
    ft_n_init_episodes: int | None = 2
    eval_episodes: int = 2
    quality_selections: tuple[str, ...] = ("first:0.1",)
    lambdas: tuple[float, ...] = (0.5, 1.0)
    transfer_tasks: tuple[str, ...] = ("drawer-open-v3",)
    adroit_tasks: tuple[str, ...] = ("door",)
    adroit_sac_steps: int = 1000  # 5 episodes: the first 30% is one
    adroit_pretrain_steps: int = 50
    adroit_ft_env_steps: int = 800  # 2 iterations of 2 envs x 200 steps


@dataclass(frozen=True)
class CpuSmall(Preset):
    """The main table at the paper's fine-tune budget (100k env steps per run) on 2 CPU cores.

    Tasks: reach, drawer-close and button-press-topdown are fine-tuned (the multi-task planner pre-trained on
    SAC first-half buffers starts low on them; button-press-topdown's first half holds no success at all);
    push-v3 is pre-training data only. The issue's core comparison (SODP, BC-only, PPO alone) runs on 3
    seeds, kl, pretrain and SODP from the single-task planners on 2. Cost in core-minutes (its measured
    parts are in the report's cost table and
    eval/README.md, "Recorded runs"): SAC data 4 x 6; the SAC-from-scratch baseline,
    100k env steps on 3 tasks, 3 x ~25; pre-training 14 + 3 x 9; 45 fine-tunes of 25 iterations x 8 envs x
    500 env steps, ~4 min each when two share the cores (~2 core-min each, the target-buffer seeding
    inside the budget); 53 lerobot-evals of 50 episodes, ~1.5 min each. About 3 hours on 2 cores."""

    name: str = "cpu-small"
    pretrain_tasks: tuple[str, ...] = ("reach-v3", "drawer-close-v3", "button-press-topdown-v3", "push-v3")
    finetune_tasks: tuple[str, ...] = ("reach-v3", "drawer-close-v3", "button-press-topdown-v3")
    sac_steps: int = 24_000
    pretrain_steps: int = 5000
    single_task_steps: int = 2500
    ft_iterations: int = 25
    seeds: tuple[int, ...] = (0, 1, 2)
    ablation_seeds: tuple[int, ...] | None = (0, 1)
    # SAC from scratch at the fine-tune budget: one seed (3 x 100k SAC steps is already ~75 core-minutes).
    sac_baseline_seeds: tuple[int, ...] | None = (0,)
    ft_eval_freq: int = 5
    # 50 lerobot-eval episodes per checkpoint and task: at 20, two standard errors of one cell are ~20 points.
    eval_episodes: int = 50
    # Its committed run pre-trained through lerobot-train (before lerobot-sodp-train existed); the step cache
    # keys on the command, so this keeps those cached planners valid.
    train_command: str = "lerobot-train"


@dataclass(frozen=True)
class CpuMultitask(Preset):
    """One planner fine-tuned on 4 tasks at once vs 4 per-task copies (the `multitask` table), 2 seeds.

    Six Meta-World tasks are pre-training data (24k SAC steps each, first 50%, as cpu-small); reach,
    drawer-close, window-close and window-open are fine-tuned; button-press-topdown and drawer-open are held
    out to measure forgetting. Each per-task copy gets 13 iterations x 8 envs x 500 = 52k env steps; the
    multi-task run gets the same total (4 x 52k = 208k, 52 iterations, 2 envs per task per iteration). Only
    `reg=bc` runs (the main table is the per-task copies); no single-task planners, no SAC baseline.
    About 2 hours on 2 cores."""

    name: str = "cpu-multitask"
    pretrain_tasks: tuple[str, ...] = (
        "reach-v3", "drawer-close-v3", "window-close-v3", "window-open-v3", "button-press-topdown-v3",
        "drawer-open-v3",
    )  # fmt: skip
    finetune_tasks: tuple[str, ...] = ("reach-v3", "drawer-close-v3", "window-close-v3", "window-open-v3")
    sac_steps: int = 24_000
    pretrain_steps: int = 5000
    single_task_steps: int = 2500
    ft_iterations: int = 13
    seeds: tuple[int, ...] = (0, 1)
    sac_baseline_seeds: tuple[int, ...] | None = ()
    variants: tuple[str, ...] = ("bc",)
    single_task_planners: bool = False
    single_task_finetune: bool = False
    ft_eval_freq: int = 4
    transfer_tasks: tuple[str, ...] = ()


@dataclass(frozen=True)
class CpuMt10(Preset):
    """The paper's headline table on MT10 at about 6 hours of 2-core compute: SODP, PPO alone and BC-only on
    all 10 tasks, 2 seeds, 100k env steps each, from one planner pre-trained on the first half of 40k-step
    SAC buffers (no task id, no reward); the SAC data runs themselves, evaluated at the end of their 40k
    steps, are the single-task SAC row; one planner fine-tuned on all 10 at once at the same total budget
    (`multitask`); forgetting on 3 tasks, seed 0 (`forgetting`). Run it with
    `--tables=main,multitask,forgetting --commit`: every finished step is committed under
    `eval/results/cpu-mt10/steps/`, so any clone continues it. Its cost is in
    eval/README.md, "Recorded runs"."""

    name: str = "cpu-mt10"
    pretrain_tasks: tuple[str, ...] = MT10
    finetune_tasks: tuple[str, ...] = MT10
    sac_steps: int = 40_000
    sac_baseline_steps: int | None = 40_000
    sac_baseline_seeds: tuple[int, ...] | None = (0,)
    pretrain_steps: int = 20_000
    single_task_steps: int = 0
    ft_iterations: int = 25
    seeds: tuple[int, ...] = (0, 1)
    variants: tuple[str, ...] = CORE_VARIANTS
    single_task_planners: bool = False
    single_task_finetune: bool = False
    multitask_seeds: tuple[int, ...] | None = (0,)
    forgetting_tasks: tuple[str, ...] | None = ("reach-v3", "drawer-close-v3", "window-open-v3")
    forgetting_variants: tuple[str, ...] | None = ("bc",)
    # One seed: each cell reruns its fine-tune (not kept in the ledger) before a 10-task evaluation.
    forgetting_seeds: tuple[int, ...] | None = (0,)
    ft_eval_freq: int = 5
    eval_episodes: int = 50
    transfer_tasks: tuple[str, ...] = ()


# SAC at paper-like scale on a CPU: sbx at one update per 2 env steps, the cheapest ratio its learning
# check finds not below one per env step (docs/decisions/0011-sac-implementation.md), checkpointed and
# resumed so that a killed run loses at most one interval, with a deterministic learning curve every 25k
# env steps.
PAPER_SCALE_SAC_ARGS = (
    "--sac.backend=sbx",
    "--sac.train_freq=2",
    "--sac.gradient_steps=1",
    "--sac.checkpoint_every=25000",
    "--resume=true",
    "--sac.eval_every=25000",
    "--sac.eval_episodes=20",
)


@dataclass(frozen=True)
class CpuMt10Paper(CpuMt10):
    """cpu-mt10 at paper-like data scale: SAC for 500k env steps per MT10 task (the MTDiff release's
    buffers are 1M), its first 50% (about 250k transitions per task) pre-training one planner; the main
    table at 3 seeds x 100k env steps per run, 50 lerobot-eval episodes per cell. SAC's learning curve every
    25k env steps is the ledger's record of the data runs. Scaffolding: its budgets are planned and tested,
    not yet run (pre-training steps are a first guess, to be set where the loss flattens)."""

    name: str = "cpu-mt10-paper"
    sac_steps: int = 500_000
    sac_args: tuple[str, ...] = PAPER_SCALE_SAC_ARGS
    # SAC's rows: the data runs scored at the end of their 500k steps (eval_episodes episodes), and at the
    # fine-tune's 100k from their learning curve (no SAC run of its own).
    sac_baseline_steps: int | None = 500_000
    sac_baseline_seeds: tuple[int, ...] | None = (0,)
    sac_curve_rows: tuple[int, ...] = (100_000,)
    goals: tuple[tuple[str, float], ...] = (
        ("first_half_successes", 8),
        ("sac_mean", 50.0),
        ("pretrained_multi_mean", 15.0),
        ("bc_mean", 50.0),
    )
    pretrain_steps: int = 100_000
    # Hours of one core: a run that a session's end stops continues from its last 10k steps.
    pretrain_save_every: int | None = 10_000
    seeds: tuple[int, ...] = (0, 1, 2)
    multitask_seeds: tuple[int, ...] | None = ()
    # About 250k frames per task: hundreds of MB, kept in the work folder only (eval/README.md says how to
    # push it to the Hub).
    commit_pretrain_data: bool = False


@dataclass(frozen=True)
class CpuMt10PaperPilot(CpuMt10Paper):
    """cpu-mt10-paper end to end on 3 tasks and one seed, so the 10-task run starts from measured costs and
    numbers: one task SAC learns late (push), one it learns by 200k env steps (window-open) and an easy one
    (reach), in the order they run. The same SAC, conversion, pre-training, fine-tune and evaluation
    settings as cpu-mt10-paper, so its SAC commands (and their learning curves) are the 10-task preset's
    for these tasks. Cost: SAC about an hour per task on one core (sbx at one update per 2 env steps, plus
    its 20-episode evaluations), then pre-training and 9 fine-tunes with their evaluations."""

    name: str = "cpu-mt10-paper-pilot"
    pretrain_tasks: tuple[str, ...] = ("push-v3", "window-open-v3", "reach-v3")
    finetune_tasks: tuple[str, ...] = ("push-v3", "window-open-v3", "reach-v3")
    seeds: tuple[int, ...] = (0,)
    forgetting_tasks: tuple[str, ...] | None = ()
    # The 10-task goals less the data goal, which counts tasks of MT10 (8 of 10).
    goals: tuple[tuple[str, float], ...] = (
        ("sac_mean", 50.0),
        ("pretrained_multi_mean", 15.0),
        ("bc_mean", 50.0),
    )


@dataclass(frozen=True)
class Gpu(Preset):
    """Documented larger preset for one GPU and >= 16 CPU cores (not run on the CPU dev machine).

    MT10 pre-training data from 200k-step SAC runs per task (the MTDiff/HarmoDT release has 1M-step buffers:
    convert those with `lerobot-sodp-convert --format=mtdiff` for the paper's own data) and the paper's
    budgets: 5e5 pre-training steps (batch 256, DP3's UNet), 100k fine-tune env steps per task (25 iterations
    x 8 envs x 500), 3 seeds, 50 evaluation episodes. SB3's SAC runs on the CPU: 10 x 200k steps at ~70
    steps/s is ~8 core-hours (~2 h with 4 in parallel). Pre-training is bound by LeRobotDataset loading (~600
    items/s per worker): 5e5 steps x 256 samples with 8 workers is ~7 h per planner, so the single-task
    planners dominate; lower single_task_steps for a quicker run."""

    name: str = "gpu"
    pretrain_tasks: tuple[str, ...] = MT10
    finetune_tasks: tuple[str, ...] = ("button-press-topdown-v3", "push-v3", "peg-insert-side-v3")
    sac_steps: int = 200_000
    pretrain_steps: int = 500_000
    single_task_steps: int = 500_000
    ft_iterations: int = 25
    seeds: tuple[int, ...] = (0, 1, 2)
    config_path: str = "policies/sodp_metaworld_unet.json"
    batch_size: int = 256
    num_workers: int = 8
    ft_eval_episodes: int = 20
    ft_eval_freq: int = 5
    eval_episodes: int = 50
    device: str = "cuda"
    torch_threads: int = 2
    parallel: int = 4
    train_slots: int = 4
    lambda_task: str | None = "button-press-topdown-v3"
    transfer_tasks: tuple[str, ...] = ("plate-slide-side-v3", "handle-pull-side-v3", "basketball-v3")
    adroit_sac_steps: int = 200_000
    adroit_pretrain_steps: int = 100_000
    adroit_ft_env_steps: int = 100_000


PRESETS: dict[str, Preset] = {
    p.name: p
    for p in (Smoke(), CpuSmall(), CpuMultitask(), CpuMt10(), CpuMt10Paper(), CpuMt10PaperPilot(), Gpu())
}
