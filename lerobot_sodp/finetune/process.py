"""The process-wide settings of a fine-tune process: torch's intra-op threads, the denormal flush and the
seeds. The console script makes them once, before `run.build_run`; no library function changes them, so
a run built in a test or a benchmark leaves its process as it found it unless it asks for this.
"""

from __future__ import annotations

import torch
from lerobot.utils.random_utils import set_seed

from lerobot_sodp.finetune.config import FinetuneConfig
from lerobot_sodp.finetune.distributed import Processes
from lerobot_sodp.finetune.precision import flush_denormals


def open_processes(device: str) -> Processes:
    """This process's place among the run's processes (accelerate's process group; gloo on a CPU)."""
    from accelerate import Accelerator

    return Processes(Accelerator(cpu=device == "cpu"))


def configure_process(ft: FinetuneConfig, seed: int, rank: int) -> None:
    """--finetune.torch_threads (None: torch's default), subnormal floats flushed to zero, and every RNG
    (torch, numpy, random) seeded with seed + rank, so each process samples its own rollouts."""
    if ft.torch_threads:
        torch.set_num_threads(ft.torch_threads)
    flush_denormals()
    set_seed(seed + rank)
