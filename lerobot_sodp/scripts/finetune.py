"""`lerobot-sodp-finetune`: RL fine-tuning of a pre-trained SODP planner or LeRobot DiffusionPolicy
(docs/method.md §3), on one task or
on several at once (one planner, one checkpoint; `--env.task=a,b,...` or `mt10`, n_envs >= the task count).

    lerobot-sodp-finetune --policy.path=outputs/pretrain/checkpoints/last/pretrained_model \
        --env.type=metaworld_state --env.task=reach-v3 --finetune.n_envs=4 --finetune.total_env_steps=100000 \
        --policy.device=cpu --output_dir=outputs/ft_reach

Distributed (each process its own envs, gradients all-reduced through accelerate's process group):
    accelerate launch --cpu --num_processes=2 -m lerobot_sodp.scripts.finetune <same flags>
    accelerate launch --multi_gpu --num_processes=2 -m lerobot_sodp.scripts.finetune <same flags>
    torchrun --nproc_per_node=2 -m lerobot_sodp.scripts.finetune <same flags>
All three run on a CPU-only machine (gloo). accelerate 1.x starts only ONE process for `--cpu` (its multi-CPU
launch needs MPI); the fine-tuner then re-runs itself under torch.distributed.run with the N processes asked
for (lerobot_sodp.finetune.launch).
"""

import logging
import math
import os
import sys
import tempfile
from contextlib import nullcontext
from pathlib import Path

from lerobot.configs import parser
from lerobot.utils.import_utils import register_third_party_plugins
from lerobot.utils.utils import init_logging
from tqdm.contrib.logging import logging_redirect_tqdm

import lerobot_sodp  # noqa: F401  (registers sodp, metaworld_state, adroit)
import lerobot_sodp.envs.toy_target  # noqa: F401  (registers sodp_toy_target, the test env)
from lerobot_sodp.cli_errors import one_line_errors, take_debug_flag
from lerobot_sodp.finetune.checkpoint import check_start
from lerobot_sodp.finetune.config import FinetuneConfig, FinetunePipelineConfig
from lerobot_sodp.finetune.launch import relaunch_cpu_processes, single_process_cpu_launch_warning
from lerobot_sodp.progress import interactive
from lerobot_sodp.scripts._help import help_requested, print_help, section_titles

PROG = "lerobot-sodp-finetune"

HELP = """\
usage: lerobot-sodp-finetune --policy.path=CHECKPOINT --env.type=ENV --env.task=TASK --output_dir=DIR [flags]

RL fine-tuning of a pre-trained {policy_types} policy (PPO over the denoising chain + a BC regulariser).

The flags a run needs:
  --policy.path=DIR|HUB_ID         the pre-trained policy: a checkpoint's pretrained_model folder or a Hub id
  --env.type=metaworld_state|adroit|pusht  the env to fine-tune in (pusht: LeRobot's, with
                                   --env.obs_type=environment_state_agent_pos)
  --env.task=TASK                  metaworld_state: an MT50 task (reach-v3), a comma list or mt10;
                                   adroit: door | hammer | pen
  --policy.device=cpu|cuda         where the planner runs (default: the checkpoint's)
  --finetune.total_env_steps=N     the budget in env steps (default {total_env_steps})
  --finetune.n_envs=N              parallel training envs (default {n_envs}; >= the number of tasks)
  --output_dir=DIR                 the run folder: checkpoints/, metrics.csv, learning_curve.png
  --resume=true                    continue the run in --output_dir from checkpoints/last
  --finetune.reg=bc|none|kl|pretrain  the regulariser (bc: SODP's)
  --debug                          keep the traceback of a usage error

The env's own flags (--env.episode_length, ...):  lerobot-sodp-finetune --env.type=metaworld_state --help
The policy's flags (--policy.*, SODPConfig's fields): lerobot-sodp-finetune --policy.type=sodp --help
"""


def push_final(cfg: FinetunePipelineConfig, checkpoint_dir: Path) -> str:
    from lerobot_sodp.envs.base import task_suite
    from lerobot_sodp.finetune import hub
    from lerobot_sodp.finetune.metrics import read_metrics
    from lerobot_sodp.finetune.paths import METRICS_CSV, pretrained_dir

    rows = read_metrics(Path(cfg.output_dir) / METRICS_CSV)
    card = hub.model_card(
        cfg.repo_id,
        base_model=str(cfg.policy.pretrained_path),
        env_type=cfg.env.type,
        task=task_suite(cfg.env).task_names()[0],
        metrics=rows[-1] if rows else None,
        policy_type=cfg.policy.type,
    )
    with tempfile.TemporaryDirectory() as tmp:
        folder = hub.stage_push_folder(pretrained_dir(checkpoint_dir), Path(tmp) / "push", card)
        return hub.push_folder(folder, cfg.repo_id, private=cfg.private)


def env_steps_used(row: dict) -> int:
    """Env steps the run took: metrics.csv's `env_steps` counts them all, the target-buffer seeding included
    (`seed_env_steps` says how many of them were seeding)."""
    return int(float(row.get("env_steps") or 0))


def final_summary(cfg: FinetunePipelineConfig, checkpoint: Path) -> str:
    """One line read back from the run folder: env steps used, the last evaluation's success with its
    episode count and standard error, the checkpoint to give lerobot-eval."""
    from lerobot_sodp.finetune.metrics import read_metrics
    from lerobot_sodp.finetune.paths import METRICS_CSV, last_checkpoint_dir

    rows = read_metrics(Path(cfg.output_dir) / METRICS_CSV)
    last_link = last_checkpoint_dir(Path(cfg.output_dir))  # the name lerobot-eval is given in the README
    named = last_link if last_link.resolve() == Path(checkpoint).resolve() else Path(checkpoint)
    last = rows[-1] if rows else {}
    evaluated = [r for r in rows if r.get("eval_success_rate") not in (None, "")]
    if evaluated:
        rate = float(evaluated[-1]["eval_success_rate"])
        n = int(float(evaluated[-1]["eval_episodes"]))
        se = math.sqrt(rate * (1.0 - rate) / n) if n else float("nan")
        success = f"final success {100 * rate:.1f}% of {n} episodes (standard error {100 * se:.1f} points)"
    else:
        success = "no evaluation (--finetune.eval_freq=-1)"
    return (
        f"Fine-tuned for {env_steps_used(last)} env steps (seeding included); {success}; "
        f"checkpoint: --policy.path={named / 'pretrained_model'}"
    )


@parser.wrap()
def _parse(cfg: FinetunePipelineConfig) -> FinetunePipelineConfig:
    return cfg


_UNJUDGED = object()


def start_run(cfg: FinetunePipelineConfig, resumed_from=_UNJUDGED):
    """This process's settings (threads, denormals, seeds: `finetune.process`), then the run built from
    `cfg` and `checkpoint.check_start`'s answer (asked here unless given)."""
    from lerobot_sodp.finetune.process import configure_process, open_processes
    from lerobot_sodp.finetune.run import build_run

    if resumed_from is _UNJUDGED:
        resumed_from = check_start(cfg)
    procs = open_processes(cfg.policy.device)
    configure_process(cfg.finetune, cfg.seed, procs.rank)
    return build_run(cfg, procs, resumed_from)


def finetune(cfg: FinetunePipelineConfig, resumed_from: Path | None) -> Path | None:
    """Build the run (from `checkpoint.check_start`'s answer), train it, push and summarise it."""
    from lerobot_sodp.finetune.trainer import train

    with one_line_errors(PROG):
        run = start_run(cfg, resumed_from)
    warning = single_process_cpu_launch_warning(run.procs.world)
    if warning:
        logging.warning(warning)
    try:
        with logs_above_the_bar():
            path = train(run)
    finally:
        run.close()
    if run.procs.is_main and path is not None:
        if cfg.push_to_hub:
            logging.info(f"Model pushed to {push_final(cfg, path)}")
        logging.info(final_summary(cfg, path))
    run.procs.acc.wait_for_everyone()
    run.procs.acc.end_training()
    return path


def logs_above_the_bar():
    """On a terminal, log lines go through tqdm.write, above the fine-tune bar instead of into it."""
    return logging_redirect_tqdm() if interactive() else nullcontext()


def main() -> None:
    take_debug_flag(sys.argv)
    if help_requested(sys.argv):
        register_third_party_plugins()
        from lerobot_sodp.finetune import config as finetune_config
        from lerobot_sodp.finetune.policies import KINDS

        defaults = FinetuneConfig()
        header = HELP.format(
            total_env_steps=defaults.total_env_steps, n_envs=defaults.n_envs, policy_types=" or ".join(KINDS)
        )
        print_help(header, _parse, section_titles(Path(finetune_config.__file__)))
    if not interactive():
        # The fine-tune bar redraws with carriage returns; in a log its per-iteration lines are the progress
        os.environ.setdefault("TQDM_DISABLE", "1")
    init_logging()
    warning = relaunch_cpu_processes()  # returns only when there is nothing to widen (or it cannot be)
    if warning:
        logging.warning(warning)
    register_third_party_plugins()
    with one_line_errors(PROG, config_errors=True):
        cfg = _parse()
        resumed_from = check_start(cfg)
    finetune(cfg, resumed_from)


if __name__ == "__main__":
    main()
