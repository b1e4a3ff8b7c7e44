"""`lerobot-sodp-finetune`: RL fine-tuning of a pre-trained SODP planner (SODP.md §3), on one task or on
several at once (one planner, one checkpoint; `--env.task=a,b,...` or `mt10`, n_envs >= the task count).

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
import tempfile
from pathlib import Path

from lerobot.configs import parser
from lerobot.utils.import_utils import register_third_party_plugins
from lerobot.utils.utils import init_logging

import lerobot_sodp  # noqa: F401  (registers sodp, metaworld_state, adroit)
import lerobot_sodp.envs.toy_target  # noqa: F401  (registers sodp_toy_target, the test env)
from lerobot_sodp.finetune.config import FinetunePipelineConfig
from lerobot_sodp.finetune.launch import relaunch_cpu_processes, single_process_cpu_launch_warning


def push_final(cfg: FinetunePipelineConfig, checkpoint_dir: Path) -> str:
    from lerobot_sodp.finetune import hub
    from lerobot_sodp.finetune.checkpoint import pretrained_dir
    from lerobot_sodp.finetune.metrics import read_metrics
    from lerobot_sodp.finetune.trainer import METRICS_CSV

    rows = read_metrics(Path(cfg.output_dir) / METRICS_CSV)
    card = hub.model_card(
        cfg.repo_id,
        base_model=str(cfg.policy.pretrained_path),
        env_type=cfg.env.type,
        task=cfg.env.task_names()[0],
        metrics=rows[-1] if rows else None,
    )
    with tempfile.TemporaryDirectory() as tmp:
        folder = hub.stage_push_folder(pretrained_dir(checkpoint_dir), Path(tmp) / "push", card)
        return hub.push_folder(folder, cfg.repo_id, private=cfg.private)


@parser.wrap()
def finetune(cfg: FinetunePipelineConfig) -> Path | None:
    from lerobot_sodp.finetune.trainer import Finetuner

    trainer = Finetuner(cfg)
    warning = single_process_cpu_launch_warning(trainer.world)
    if warning:
        logging.warning(warning)
    try:
        path = trainer.run()
    finally:
        trainer.close()
    if trainer.is_main and path is not None:
        logging.info(f"Final checkpoint: {path}")
        if cfg.push_to_hub:
            logging.info(f"Model pushed to {push_final(cfg, path)}")
    trainer.acc.wait_for_everyone()
    trainer.acc.end_training()
    return path


def main() -> None:
    init_logging()
    warning = relaunch_cpu_processes()  # returns only when there is nothing to widen (or it cannot be)
    if warning:
        logging.warning(warning)
    register_third_party_plugins()
    finetune()


if __name__ == "__main__":
    main()
