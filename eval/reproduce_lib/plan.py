"""The step graph of one reproduction: which CLI runs with which flags, and what depends on what.

`Plan` holds the steps and the step builders the tables share (SAC, conversion, pre-training, fine-tuning,
evaluation); each table adds its own steps with them (`tables/`). Step names are derived from the values
that change their output (task, steps, seed, data selection, variant), so a step shared by two tables (the
lambda = 1 run is the main table's `bc` run; the SAC baseline with the data run's seed and budget is the data
run) is one cached step. A step's command is also its config hash (`ledger.py`): a builder that changes a
command's text makes every finished step it builds, and everything downstream, run again.
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

from eval.reproduce_lib.buffers import BUFFER_STATS, write_buffer_stats
from eval.reproduce_lib.presets import MAIN_SELECT, VARIANTS, Preset
from eval.reproduce_lib.steps import Step, step_dir
from eval.runs import BIN, REPO_ROOT

# What the ledger keeps of each kind of step, relative to its folder (ledger.py), and what dependents read.
CKPT = "out/checkpoints/last/pretrained_model"
EVAL_SUMMARY = "out/eval_summary.json"
FINETUNE_KEEP = ("out/metrics.csv", "out/learning_curve.png")
# The SAC evaluator runs as a script by path: its path is part of the evaluation steps' commands.
SAC_EVAL = Path(__file__).resolve().parent / "sac_eval.py"


def selection_tag(select: str) -> str:
    """A --select value as it appears in step names (first:0.5 -> first0.5)."""
    return select.replace(":", "")


def weight_tag(x: float) -> str:
    """A BC weight as it appears in variant names and flags (1.0 -> 1)."""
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
    """The steps of one reproduction in priority order (the scheduler starts them in this order as their
    inputs are ready), and its planners by label."""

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
            *self.preset.sac_args,
        ]
        meta = {"kind": "sac", "task": task, "steps": steps, "seed": seed}
        outputs = (f"out/{task}.npz", f"out/{task}_sac.zip")
        curve = (f"out/{task}_curve.json",) if any(a.startswith("--sac.eval_every=") for a in cmd) else ()
        return self.add(
            Step(name, cmd, env=self.env(), meta=meta, keep=(BUFFER_STATS, *curve), provides=outputs,
                 summarize=lambda folder, task=task: write_buffer_stats(folder / "out" / f"{task}.npz"),
                 resumable="--resume=true" in cmd)
        )  # fmt: skip

    def sac_buffer(self, task: str) -> Path:
        return self.out(f"sac_{task}_n{self.preset.sac_steps}_seed{self.preset.collect_seed}") / f"{task}.npz"

    # ---- (2) conversion
    def dataset(self, tasks: tuple[str, ...], select: str) -> tuple[str, Path, str]:
        label = ("multi" if len(tasks) > 1 else f"single-{tasks[0]}") + f"_{selection_tag(select)}"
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
        # the multi-task pre-training set is committed where the preset says it is small enough; the others
        # are rebuilt from the SAC buffers when a step needs them
        committed = len(tasks) > 1 and select == MAIN_SELECT and self.preset.commit_pretrain_data
        keep = ("out",) if committed else ()
        self.add(
            Step(name, cmd, deps=sacs, env=self.env(), prepare=link_inputs, meta=meta, keep=keep,
                 provides=("out/meta/info.json",))
        )  # fmt: skip
        return name, self.out(name), repo_id

    # ---- (3) pre-training
    def planner(self, tasks: tuple[str, ...], select: str, steps: int) -> Planner:
        label = ("multi" if len(tasks) > 1 else f"single-{tasks[0]}") + (
            "" if select == MAIN_SELECT else f"-{selection_tag(select)}"
        )
        if label in self.planners:
            return self.planners[label]
        data = self.dataset(tasks, select)
        return self.pretrain(label, data, tasks, select, steps, self.preset.config_path, "metaworld_state")

    def pretrain(
        self,
        label: str,
        data: tuple[str, Path, str],
        tasks: tuple[str, ...],
        select: str,
        steps: int,
        config_path: str,
        env_type: str,
    ) -> Planner:
        """lerobot-train (or the preset's train command) of planner `label` on `data` (its conversion step,
        root and repo id)."""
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
            f"--save_freq={min(p.pretrain_save_every or steps, steps)}",
            f"--log_freq={max(steps // 10, 1)}",
            f"--output_dir={self.out(name)}",
            *p.extra_train_args,
        ]
        meta = {"kind": "pretrain", "label": label, "steps": steps}
        # the multi-task planner is what every main-table step starts from: committed with the ledger
        keep = (CKPT,) if label == "multi" else (f"{CKPT}/config.json",)
        resumable = p.pretrain_save_every is not None
        self.add(
            Step(name, cmd, deps=(data_step,), slots=p.train_slots, env=self.env(), meta=meta, keep=keep,
                 provides=(f"{CKPT}/model.safetensors",), gpus=self.gpus(1.0), resumable=resumable,
                 continue_cmd=self.continue_training if resumable else None)
        )  # fmt: skip
        ckpt = step_dir(self.work, name) / CKPT
        planner = Planner(label, name, ckpt, data_step, root, repo_id, tasks, select, steps, env_type)
        self.planners[label] = planner
        return planner

    def continue_training(self, folder: Path) -> list[str] | None:
        """lerobot-train's own resume of an interrupted pre-training step from its last checkpoint (the
        run's saved config holds its data, budget and output folder); None before its first checkpoint."""
        config = folder / CKPT / "train_config.json"
        if not config.is_file():
            return None
        return [str(BIN / self.preset.train_command), "--resume=true", f"--config_path={config}",
                f"--output_dir={folder / 'out'}"]  # fmt: skip

    # ---- (4) fine-tuning
    def finetune(self, planner: Planner, task: str, variant: str, seed: int) -> str:
        """variant: a VARIANTS key, or bc_lam<x> (reg=bc with reg_weight x)."""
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
            flags.append(f"--finetune.reg_weight={weight_tag(weight)}")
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
        return self.add(Step(name, cmd, deps=deps, env=self.env(), meta=meta, **self.finetune_outputs()))

    def finetune_and_evaluate(self, planner: Planner, task: str, variant: str, seed: int) -> str:
        """`finetune`, then lerobot-eval of its checkpoint on its task right after it (in plan order)."""
        run = self.finetune(planner, task, variant, seed)
        self.evaluate(run, self.ft_ckpt(run), (task,), task, env_type=planner.env_type)
        return run

    def finetune_outputs(self) -> dict:
        """The ledger keeps a fine-tune's metrics and curve, not the checkpoint its evaluations read."""
        return {"keep": FINETUNE_KEEP, "provides": (f"{CKPT}/model.safetensors",), "gpus": self.gpus(0.25)}

    def gpus(self, share: float) -> float:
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
        meta = {"kind": "eval", "model": model_step, "tasks": tasks, "ddim_steps": ddim_steps, "label": label}
        return self.add(Step(name, cmd, deps=(model_step,), env=self.env(), meta=meta, gpus=self.gpus(0.25),
                             keep=(EVAL_SUMMARY,), summarize=write_eval_summary))  # fmt: skip

    def evaluate_sac(self, sac_step: str, task: str) -> str:
        """The SAC evaluator (`sac_eval.py`) on a SAC run's final model: the SAC row's number."""
        p = self.preset
        name = f"eval_{sac_step}"
        cmd = [
            sys.executable,
            str(SAC_EVAL),
            f"--model={self.out(sac_step) / f'{task}_sac.zip'}",
            f"--task={task}",
            f"--n_episodes={p.eval_episodes}",
            f"--seed={p.eval_seed}",
            f"--output={self.out(name) / 'eval_info.json'}",
        ]
        meta = {"kind": "eval", "model": sac_step, "tasks": (task,)}
        return self.add(Step(name, cmd, deps=(sac_step,), env=self.env(), meta=meta, keep=(EVAL_SUMMARY,),
                             summarize=write_eval_summary))  # fmt: skip

    def success(
        self, model_step: str, task: str, ddim_steps: int | None = None, label: str | None = None
    ) -> float | None:
        """pc_success of `model_step` on `task` from the first finished evaluation that covers it (at its own
        DDIM steps, or at `ddim_steps`; only the evaluation labelled `label` when given)."""
        for s in self.find(kind="eval", model=model_step):
            if s.meta.get("ddim_steps") != ddim_steps or label not in (None, s.meta.get("label")):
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
