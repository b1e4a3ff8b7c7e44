"""`lerobot-sodp-finetune`: per-task RL fine-tuning of a pre-trained SODP planner (SODP.md §3).

    lerobot-sodp-finetune --policy.path=outputs/pretrain/checkpoints/last/pretrained_model \
        --env.type=metaworld_state --env.task=reach-v3 --finetune.n_envs=4 --finetune.total_env_steps=100000 \
        --policy.device=cpu --output_dir=outputs/ft_reach

Distributed (each process its own envs, gradients all-reduced through accelerate's process group):
    accelerate launch --multi_gpu --num_processes=2 -m lerobot_sodp.scripts.finetune <same flags>
    torchrun --nproc_per_node=2 -m lerobot_sodp.scripts.finetune <same flags>
Both work on a CPU-only machine (gloo). `accelerate launch --cpu --num_processes=2` does not: in accelerate
1.x `--cpu` selects its one-process launcher (several CPU processes need MPI there), so one process runs; the
CLI says so in a warning.
"""

import logging
import os
import tempfile
from pathlib import Path

from lerobot.configs import parser
from lerobot.utils.import_utils import register_third_party_plugins
from lerobot.utils.utils import init_logging

import lerobot_sodp  # noqa: F401  (registers sodp, metaworld_state, adroit)
import lerobot_sodp.finetune.toy_env  # noqa: F401  (registers sodp_toy_target)
from lerobot_sodp.finetune.config import FinetunePipelineConfig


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


def single_process_cpu_launch_warning(world_size: int) -> str | None:
    """The warning for `accelerate launch --cpu --num_processes>1`, which starts one process only (it sets
    MASTER_ADDR for the processes it never starts)."""
    use_cpu = os.environ.get("ACCELERATE_USE_CPU", "").lower() in ("1", "true", "yes")
    if world_size == 1 and use_cpu and "MASTER_ADDR" in os.environ and "WORLD_SIZE" not in os.environ:
        return (
            "accelerate launch --cpu started ONE process (accelerate's --cpu launcher does not start several "
            "without MPI). For N processes on CPU run `accelerate launch --multi_gpu --num_processes=N -m "
            "lerobot_sodp.scripts.finetune ...` or `torchrun --nproc_per_node=N -m "
            "lerobot_sodp.scripts.finetune ...`; without GPUs they run on the CPU."
        )
    return None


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
    register_third_party_plugins()
    finetune()


if __name__ == "__main__":
    main()
