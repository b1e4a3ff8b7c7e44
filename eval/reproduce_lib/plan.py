"""The step graph of one reproduction: which CLI runs with which flags, and what depends on what.

Step names are derived from the values that change their output (task, steps, seed, data selection, variant),
so a step shared by two tables (the lambda = 1 run is the main table's `bc` run; the SAC baseline with the
data run's seed and budget is the data run) is one cached step.
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

from reproduce_lib.presets import CORE_VARIANTS, EPISODE_LENGTH, VARIANTS, Preset
from reproduce_lib.steps import Step, step_dir

# What the ledger keeps of each kind of step, relative to its folder (ledger.py), and what dependents read.
CKPT = "out/checkpoints/last/pretrained_model"
EVAL_SUMMARY = "out/eval_summary.json"
BUFFER_STATS = "out/buffer_stats.json"
FINETUNE_KEEP = ("out/metrics.csv", "out/learning_curve.png")

REPO_ROOT = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
TABLES = ("main", "transfer", "forgetting", "quality", "lambda", "adroit", "multitask")
MAIN_SELECT = "first:0.5"
NEAR_OPTIMAL = "last:0.5"
# docs/method.md §1: on Adroit the planner pre-trains on the first 30% of an RL agent's experience per task.
ADROIT_SELECT = "first:0.3"
ADROIT_CONFIG = "policies/sodp_adroit_pointcloud.json"


def _sel(select: str) -> str:
    return select.replace(":", "")


def _lam(x: float) -> str:
    return f"{x:g}"


@dataclass
class Planner:
    """A pre-trained checkpoint: its pre-training step and the dataset it learned from."""

    label: str
    step: str
    ckpt: Path
    data_step: str
    data_root: Path
    repo_id: str
    tasks: tuple[str, ...]
    select: str
    steps: int
    env_type: str = "metaworld_state"


@dataclass
class Plan:
    preset: Preset
    tables: tuple[str, ...]
    work: Path
    steps: dict[str, Step] = field(default_factory=dict)
    planners: dict[str, Planner] = field(default_factory=dict)

    # ---- generic helpers
    def add(self, step: Step) -> str:
        if step.name not in self.steps:
            self.steps[step.name] = step
        return step.name

    def out(self, name: str) -> Path:
        return step_dir(self.work, name) / "out"

    def env(self) -> dict[str, str]:
        env = {
            "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
            "WANDB_MODE": "disabled",
            "HF_HUB_OFFLINE": "1",
            "HF_DATASETS_OFFLINE": "1",
            "TOKENIZERS_PARALLELISM": "false",
        }
        if self.preset.omp_threads is not None:
            env["OMP_NUM_THREADS"] = env["MKL_NUM_THREADS"] = str(self.preset.omp_threads)
        return env

    def find(self, **meta) -> list[Step]:
        """Steps whose meta has all the given items."""
        return [s for s in self.steps.values() if all(s.meta.get(k) == v for k, v in meta.items())]

    # ---- (1) SAC
    def sac(self, task: str, steps: int, seed: int) -> str:
        name = f"sac_{task}_n{steps}_seed{seed}"
        cmd = [
            str(BIN / "lerobot-sodp-collect"),
            "--behavior=sac",
            f"--sac.steps={steps}",
            "--env.type=metaworld_state",
            f"--env.task={task}",
            f"--seed={seed}",
            f"--output_dir={self.out(name)}",
            "--progress=false",
        ]
        meta = {"kind": "sac", "task": task, "steps": steps, "seed": seed}
        outputs = (f"out/{task}.npz", f"out/{task}_sac.zip")
        return self.add(
            Step(name, cmd, env=self.env(), meta=meta, keep=(BUFFER_STATS,), provides=outputs,
                 summarize=lambda folder, task=task: write_buffer_stats(folder / "out" / f"{task}.npz"))
        )  # fmt: skip

    def sac_buffer(self, task: str) -> Path:
        return self.out(f"sac_{task}_n{self.preset.sac_steps}_seed{self.preset.collect_seed}") / f"{task}.npz"

    # ---- (2) conversion
    def dataset(self, tasks: tuple[str, ...], select: str) -> tuple[str, Path, str]:
        label = ("multi" if len(tasks) > 1 else f"single-{tasks[0]}") + f"_{_sel(select)}"
        name = f"data_{label}"
        sacs = tuple(self.sac(t, self.preset.sac_steps, self.preset.collect_seed) for t in tasks)
        buffers = [self.sac_buffer(t) for t in tasks]

        def link_inputs(folder: Path, buffers=buffers) -> None:
            """The converter reads a folder of <task>.npz: link this dataset's buffers into one."""
            (folder / "input").mkdir()
            for buf in buffers:
                (folder / "input" / buf.name).symlink_to(buf)

        repo_id = f"local/{label}"
        cmd = [
            str(BIN / "lerobot-sodp-convert"),
            "--format=flat",
            f"--input={step_dir(self.work, name) / 'input'}",
            f"--tasks={','.join(tasks)}",
            f"--select={select}",
            f"--repo_id={repo_id}",
            f"--root={self.out(name)}",
            "--progress=false",
        ]
        meta = {"kind": "data", "tasks": tasks, "select": select}
        # the multi-task pre-training set is small enough to commit; the others are rebuilt when needed
        keep = ("out",) if len(tasks) > 1 and select == MAIN_SELECT else ()
        self.add(
            Step(name, cmd, deps=sacs, env=self.env(), prepare=link_inputs, meta=meta, keep=keep,
                 provides=("out/meta/info.json",))
        )  # fmt: skip
        return name, self.out(name), repo_id

    # ---- (3) pre-training
    def planner(self, tasks: tuple[str, ...], select: str, steps: int) -> Planner:
        label = ("multi" if len(tasks) > 1 else f"single-{tasks[0]}") + (
            "" if select == MAIN_SELECT else f"-{_sel(select)}"
        )
        if label in self.planners:
            return self.planners[label]
        data = self.dataset(tasks, select)
        return self._pretrain(label, data, tasks, select, steps, self.preset.config_path, "metaworld_state")

    def _pretrain(
        self,
        label: str,
        data: tuple[str, Path, str],
        tasks: tuple[str, ...],
        select: str,
        steps: int,
        config_path: str,
        env_type: str,
    ) -> Planner:
        data_step, root, repo_id = data
        name = f"pretrain_{data_step.removeprefix('data_')}_s{steps}"
        p = self.preset
        cmd = [
            str(BIN / p.train_command),
            f"--config_path={REPO_ROOT / config_path}",
            f"--dataset.repo_id={repo_id}",
            f"--dataset.root={root}",
            f"--policy.device={p.device}",
            f"--steps={steps}",
            f"--batch_size={p.batch_size}",
            f"--num_workers={p.num_workers}",
            f"--save_freq={steps}",
            f"--log_freq={max(steps // 10, 1)}",
            f"--output_dir={self.out(name)}",
            *p.extra_train_args,
        ]
        meta = {"kind": "pretrain", "label": label, "steps": steps}
        # the multi-task planner is what every main-table step starts from: committed with the ledger
        keep = (CKPT,) if label == "multi" else (f"{CKPT}/config.json",)
        self.add(
            Step(name, cmd, deps=(data_step,), slots=p.train_slots, env=self.env(), meta=meta, keep=keep,
                 provides=(f"{CKPT}/model.safetensors",), gpus=self._gpus(1.0))
        )  # fmt: skip
        ckpt = step_dir(self.work, name) / CKPT
        planner = Planner(label, name, ckpt, data_step, root, repo_id, tasks, select, steps, env_type)
        self.planners[label] = planner
        return planner

    # ---- Adroit (point clouds): SAC that records point clouds, DP3 zarr conversion, the point-cloud planner
    def adroit_planner(self, task: str) -> Planner:
        p = self.preset
        label = f"adroit-{task}"
        if label in self.planners:
            return self.planners[label]
        sac = f"sac_adroit-{task}_n{p.adroit_sac_steps}_seed{p.collect_seed}"
        cmd = [
            str(BIN / "lerobot-sodp-collect"),
            "--behavior=sac",
            f"--sac.steps={p.adroit_sac_steps}",
            "--env.type=adroit",
            f"--env.task={task}",
            f"--seed={p.collect_seed}",
            f"--output_dir={self.out(sac)}",
            "--progress=false",
        ]
        meta = {"kind": "collect_adroit", "task": task, "steps": p.adroit_sac_steps, "seed": p.collect_seed}
        self.add(Step(sac, cmd, env=self.env(), meta=meta, provides=(f"out/{task}.zarr",)))
        data = f"data_{label}_{_sel(ADROIT_SELECT)}"
        repo_id = f"local/{label}"
        cmd = [
            str(BIN / "lerobot-sodp-convert"),
            "--format=dp3_zarr",
            f"--input={self.out(sac) / f'{task}.zarr'}",
            f"--task={task}",
            f"--select={ADROIT_SELECT}",
            f"--repo_id={repo_id}",
            f"--root={self.out(data)}",
            "--progress=false",
        ]
        meta = {"kind": "data", "tasks": (task,), "select": ADROIT_SELECT}
        self.add(Step(data, cmd, deps=(sac,), env=self.env(), meta=meta, provides=("out/meta/info.json",)))
        return self._pretrain(
            label, (data, self.out(data), repo_id), (task,), ADROIT_SELECT, p.adroit_pretrain_steps,
            ADROIT_CONFIG, "adroit",
        )  # fmt: skip

    # ---- (4) fine-tuning
    def finetune(self, planner: Planner, task: str, variant: str, seed: int) -> str:
        """variant: a VARIANTS key, or bc_lam<x> (reg=bc with bc_weight x)."""
        p = self.preset
        if variant.startswith("bc_lam"):
            reg, objective, weight = "bc", "ppo", float(variant.removeprefix("bc_lam"))
            if weight == 1.0:
                variant = "bc"  # the main table's run
        else:
            (reg, objective), weight = VARIANTS[variant], 1.0
        name = f"ft_{task}_{planner.label}_{variant}_seed{seed}"
        flags = [f"--finetune.reg={reg}"]
        if objective != "ppo":
            flags.append(f"--finetune.objective={objective}")
        if weight != 1.0:
            flags.append(f"--finetune.bc_weight={_lam(weight)}")
        if reg == "pretrain":
            flags += [
                f"--finetune.pretrain_dataset.root={planner.data_root}",
                f"--finetune.pretrain_dataset.repo_id={planner.repo_id}",
            ]
        if p.ft_n_init_episodes is not None:
            flags.append(f"--finetune.n_init_episodes={p.ft_n_init_episodes}")
        if p.ft_ddim_steps is not None:
            flags.append(f"--finetune.ddim_steps={p.ft_ddim_steps}")
        adroit = planner.env_type == "adroit"
        cmd = [
            str(BIN / "lerobot-sodp-finetune"),
            f"--policy.path={planner.ckpt}",
            f"--env.type={planner.env_type}",
            f"--env.task={task}",
            f"--finetune.n_envs={p.n_envs}",
            f"--finetune.total_env_steps={p.adroit_ft_env_steps if adroit else p.ft_total_env_steps_flag}",
            *flags,
            f"--finetune.n_eval_episodes={p.ft_eval_episodes}",
            f"--finetune.eval_freq={p.ft_eval_freq}",
            f"--finetune.torch_threads={p.torch_threads}",
            f"--policy.device={p.device}",
            f"--seed={seed}",
            f"--output_dir={self.out(name)}",
            *p.extra_finetune_args,
        ]
        deps = (planner.step, planner.data_step) if reg == "pretrain" else (planner.step,)
        meta = {
            "kind": "finetune",
            "task": task,
            "planner": planner.label,
            "variant": variant,
            "bc_weight": weight,
            "seed": seed,
            "env_type": planner.env_type,
        }
        return self.add(Step(name, cmd, deps=deps, env=self.env(), meta=meta, **self._finetune_outputs()))

    def finetune_multi(self, planner: Planner, tasks: tuple[str, ...], seed: int) -> str:
        """One SODP (`reg=bc`) run over all `tasks` at once, with the env-step budget of len(tasks) per-task
        runs (the same number of iterations per task; each iteration gives every task n_envs / len(tasks)
        envs)."""
        p = self.preset
        name = f"ftmt_{'+'.join(tasks)}_{planner.label}_bc_seed{seed}"
        budget = len(tasks) * p.ft_env_steps - p.n_envs * EPISODE_LENGTH // 8  # see ft_total_env_steps_flag
        flags = [f"--finetune.n_init_episodes={p.ft_n_init_episodes}"] if p.ft_n_init_episodes else []
        if p.ft_ddim_steps is not None:
            flags.append(f"--finetune.ddim_steps={p.ft_ddim_steps}")
        cmd = [
            str(BIN / "lerobot-sodp-finetune"),
            f"--policy.path={planner.ckpt}",
            f"--env.type={planner.env_type}",
            f"--env.task={','.join(tasks)}",
            f"--finetune.n_envs={p.n_envs}",
            f"--finetune.total_env_steps={budget}",
            "--finetune.reg=bc",
            *flags,
            f"--finetune.n_eval_episodes={p.ft_eval_episodes}",
            f"--finetune.eval_freq={p.ft_eval_freq * len(tasks)}",
            f"--finetune.torch_threads={p.torch_threads}",
            f"--policy.device={p.device}",
            f"--seed={seed}",
            f"--output_dir={self.out(name)}",
            *p.extra_finetune_args,
        ]
        meta = {"kind": "finetune_multi", "tasks": tasks, "planner": planner.label, "seed": seed}
        outputs = self._finetune_outputs()
        return self.add(Step(name, cmd, deps=(planner.step,), env=self.env(), meta=meta, **outputs))

    def _finetune_outputs(self) -> dict:
        """The ledger keeps a fine-tune's metrics and curve, not the checkpoint its evaluations read."""
        return {"keep": FINETUNE_KEEP, "provides": (f"{CKPT}/model.safetensors",), "gpus": self._gpus(0.25)}

    def _gpus(self, share: float) -> float:
        """A step's GPU request for Ray: `share` of a GPU on a CUDA preset (0.25: four share one), else 0."""
        return share if self.preset.device.startswith("cuda") else 0.0

    def ft_ckpt(self, name: str) -> Path:
        return step_dir(self.work, name) / CKPT

    # ---- (5) evaluation
    def evaluate(
        self,
        model_step: str,
        ckpt: Path,
        tasks: tuple[str, ...],
        label: str,
        env_type: str = "metaworld_state",
        ddim_steps: int | None = None,
    ) -> str:
        """lerobot-eval of one checkpoint on one or more tasks (one task group each in eval_info.json);
        `ddim_steps` samples with that many DDIM steps instead of the checkpoint's own."""
        p = self.preset
        name = f"eval_{model_step}__{label}" + (f"_ddim{ddim_steps}" if ddim_steps else "")
        cmd = [
            str(BIN / "lerobot-eval"),
            f"--policy.path={ckpt}",
            f"--env.type={env_type}",
            f"--env.task={','.join(tasks)}",
            f"--eval.n_episodes={p.eval_episodes}",
            f"--eval.batch_size={p.eval_episodes}",
            "--eval.use_async_envs=false",
            "--env.render_size=64",
            *(["--env.render_frames=false"] if env_type == "metaworld_state" else []),
            f"--policy.device={p.device}",
            *([f"--policy.num_inference_steps={ddim_steps}"] if ddim_steps else []),
            f"--seed={p.eval_seed}",
            f"--output_dir={self.out(name)}",
        ]
        meta = {"kind": "eval", "model": model_step, "tasks": tasks, "ddim_steps": ddim_steps}
        return self.add(Step(name, cmd, deps=(model_step,), env=self.env(), meta=meta, gpus=self._gpus(0.25),
                             keep=(EVAL_SUMMARY,), summarize=write_eval_summary))  # fmt: skip

    def evaluate_sac(self, sac_step: str, task: str) -> str:
        p = self.preset
        name = f"eval_{sac_step}"
        cmd = [
            sys.executable,
            str(Path(__file__).resolve().parent / "sac_eval.py"),
            f"--model={self.out(sac_step) / f'{task}_sac.zip'}",
            f"--task={task}",
            f"--n_episodes={p.eval_episodes}",
            f"--seed={p.eval_seed}",
            f"--output={self.out(name) / 'eval_info.json'}",
        ]
        meta = {"kind": "eval", "model": sac_step, "tasks": (task,)}
        return self.add(Step(name, cmd, deps=(sac_step,), env=self.env(), meta=meta, keep=(EVAL_SUMMARY,),
                             summarize=write_eval_summary))  # fmt: skip

    def success(self, model_step: str, task: str, ddim_steps: int | None = None) -> float | None:
        """pc_success of `model_step` on `task` from the first finished evaluation that covers it (at its own
        DDIM steps, or at `ddim_steps`)."""
        for s in self.find(kind="eval", model=model_step):
            if s.meta.get("ddim_steps") != ddim_steps:
                continue
            if task not in s.meta["tasks"]:
                continue
            info = eval_info_path(step_dir(self.work, s.name))
            if (step_dir(self.work, s.name) / "done.json").exists() and info is not None:
                group = json.loads(info.read_text())["per_group"].get(task)
                if group is not None:
                    return float(group["pc_success"])
        return None


def eval_info_path(folder: Path) -> Path | None:
    """lerobot-eval's eval_info.json, or its summary when the step was restored from the ledger."""
    for rel in ("out/eval_info.json", EVAL_SUMMARY):
        if (folder / rel).exists():
            return folder / rel
    return None


def _drop_videos(value):
    if isinstance(value, dict):
        return {k: _drop_videos(v) for k, v in value.items() if "video" not in k}
    if isinstance(value, list):
        return [_drop_videos(v) for v in value]
    return value


def write_eval_summary(folder: Path) -> None:
    """eval_info.json without its video paths (they point into the work folder): what the ledger keeps."""
    info = json.loads((folder / "out" / "eval_info.json").read_text())
    (folder / EVAL_SUMMARY).write_text(json.dumps(_drop_videos(info), indent=1) + "\n")


def write_buffer_stats(buffer: Path) -> None:
    """Episodes, transitions and success share of a SAC buffer and its halves, for the report's data table
    once the buffer itself (not committed) is gone."""
    from reproduce_lib.results import halves_stats  # results imports this module

    (buffer.parent / Path(BUFFER_STATS).name).write_text(json.dumps(halves_stats(buffer), indent=1) + "\n")


def _add_sac_baselines(plan: Plan) -> None:
    """SAC from scratch with the baseline budget (seed == collect_seed and the same budget: the data run)."""
    for seed in plan.preset.baseline_seeds:
        for task in plan.preset.finetune_tasks:
            plan.evaluate_sac(plan.sac(task, plan.preset.baseline_sac_steps, seed), task)


def heldout_tasks(preset: Preset) -> tuple[str, ...]:
    """Pre-training tasks that are not fine-tuned on: where forgetting is measured."""
    return tuple(t for t in preset.pretrain_tasks if t not in preset.finetune_tasks)


def build_plan(preset: Preset, tables: tuple[str, ...], work: Path) -> Plan:
    """All steps of the requested tables, in priority order (data, pre-training, fine-tuning, evaluation)."""
    unknown = [t for t in tables if t not in TABLES]
    if unknown:
        raise ValueError(f"--tables: unknown {unknown}; choose from {','.join(TABLES)}")
    plan = Plan(preset, tables, Path(work))
    p = preset
    all_tasks = tuple(p.pretrain_tasks)

    # (1)+(2) data: the multi-task halves, single-task first halves (quality sets when asked)
    for t in all_tasks:
        plan.sac(t, p.sac_steps, p.collect_seed)
    if p.baseline_sac_steps == p.sac_steps:
        # the data runs are SAC's row: evaluated while their models are here (the ledger does not keep them)
        _add_sac_baselines(plan)
    plan.dataset(all_tasks, MAIN_SELECT)
    plan.dataset(all_tasks, NEAR_OPTIMAL)
    for t in p.finetune_tasks if p.single_task_planners else ():
        plan.dataset((t,), MAIN_SELECT)
    # (3) pre-training: multi-task first (the critical path), then single-task
    multi = plan.planner(all_tasks, MAIN_SELECT, p.pretrain_steps)
    singles = {
        t: plan.planner((t,), MAIN_SELECT, p.single_task_steps)
        for t in p.finetune_tasks
        if p.single_task_planners
    }
    plan.evaluate(multi.step, multi.ckpt, all_tasks, "all")
    if p.ft_ddim_steps is not None:  # what the fine-tune's shorter chain costs before any update
        plan.evaluate(multi.step, multi.ckpt, tuple(p.finetune_tasks), "ft", ddim_steps=p.ft_ddim_steps)
    for t, single in singles.items():
        plan.evaluate(single.step, single.ckpt, (t,), t)

    # (4) fine-tuning, main table first: the core variants seed by seed (an interrupted run leaves every
    # variant with the same seeds), each run's evaluation right after it; SAC from scratch; then the
    # ablations the same way; the extra tables' planners and runs after that
    main_runs = []
    core = [v for v in p.variants if v in CORE_VARIANTS]
    ablations = [v for v in p.variants if v not in CORE_VARIANTS]
    for group in (core, ablations):
        seeds = sorted({seed for v in group for seed in p.seeds_of(v)})
        for seed in seeds:
            for variant in (v for v in group if seed in p.seeds_of(v)):
                for task in p.finetune_tasks:
                    main_runs.append(plan.finetune(multi, task, variant, seed))
                    plan.evaluate(main_runs[-1], plan.ft_ckpt(main_runs[-1]), (task,), task)
        if group is core:
            _add_sac_baselines(plan)
    if p.single_task_finetune:
        for seed in p.seeds_of("single_bc"):
            for t, single in singles.items():
                plan.finetune(single, t, "bc", seed)
    quality = {}
    if "quality" in tables:
        for sel in (*p.quality_selections, NEAR_OPTIMAL):
            quality[sel] = plan.planner(all_tasks, sel, p.pretrain_steps)
            plan.evaluate(quality[sel].step, quality[sel].ckpt, tuple(p.finetune_tasks), "ft")
    if "lambda" in tables:
        for seed in p.seeds:
            for lam in p.lambdas:
                plan.finetune(multi, p.lambda_on, f"bc_lam{_lam(lam)}", seed)
    if "quality" in tables:
        for seed in p.seeds:
            for planner in quality.values():
                for task in p.finetune_tasks:
                    plan.finetune(planner, task, "bc", seed)
    if "transfer" in tables:
        if not singles:
            raise ValueError(
                f"--tables=transfer compares with a single-task planner; preset {p.name} pre-trains none "
                "(single_task_planners=False)"
            )
        source = singles[p.finetune_tasks[0]]
        for planner in (multi, source):
            plan.evaluate(planner.step, planner.ckpt, tuple(p.transfer_tasks), "transfer")
            for seed in p.seeds:
                for task in p.transfer_tasks:
                    plan.finetune(planner, task, "bc", seed)
    if "adroit" in tables:
        for task in p.adroit_tasks:
            planner = plan.adroit_planner(task)
            plan.evaluate(planner.step, planner.ckpt, (task,), task, env_type="adroit")
            for seed in p.seeds:
                plan.finetune(planner, task, "bc", seed)
    # (5) evaluation of every fine-tuned checkpoint on its task (and on the others for forgetting)
    for s in plan.find(kind="finetune"):
        task = s.meta["task"]
        plan.evaluate(s.name, plan.ft_ckpt(s.name), (task,), task, env_type=s.meta["env_type"])
    if "multitask" in tables:
        held_out = heldout_tasks(p)
        for seed in p.seeds if p.multitask_seeds is None else p.multitask_seeds:
            run = plan.finetune_multi(multi, tuple(p.finetune_tasks), seed)
            plan.evaluate(run, plan.ft_ckpt(run), tuple(p.finetune_tasks), "ft")
            if held_out:
                plan.evaluate(run, plan.ft_ckpt(run), held_out, "heldout")
        for s in plan.find(kind="finetune", planner="multi", variant="bc"):
            if held_out and s.meta["task"] in p.finetune_tasks:
                plan.evaluate(s.name, plan.ft_ckpt(s.name), held_out, "heldout")
    if "forgetting" in tables:
        # after the main table; a clone that reaches these without the (uncommitted) fine-tuned checkpoints
        # runs those fine-tunes again for them
        for name in main_runs:
            _add_forgetting_eval(plan, name)
    return plan


def _add_forgetting_eval(plan: Plan, run: str) -> None:
    """The `forgetting` table's evaluation of a main-table run on every other pre-training task."""
    p, meta = plan.preset, plan.steps[run].meta
    if p.forgetting_tasks is not None and meta["task"] not in p.forgetting_tasks:
        return
    if p.forgetting_variants is not None and meta["variant"] not in p.forgetting_variants:
        return
    others = tuple(t for t in p.pretrain_tasks if t != meta["task"])
    if others:
        plan.evaluate(run, plan.ft_ckpt(run), others, "others")
