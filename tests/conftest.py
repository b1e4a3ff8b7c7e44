import os

# Set before any MuJoCo / Hub import: headless rendering through Mesa's EGL, and no network.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
os.environ.setdefault("WANDB_MODE", "disabled")


import random  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402  (the environment above is set before anything imports MuJoCo or the Hub)
import torch  # noqa: E402


@pytest.fixture(autouse=True)
def process_wide_state():
    """Each test starts from torch's defaults (threads, no denormal flush, seeds) and gives them back: a
    fine-tune run sets them for the whole process, so otherwise a result would depend on which tests ran
    before it in the same worker."""
    threads = torch.get_num_threads()
    rng = (torch.random.get_rng_state(), np.random.get_state(), random.getstate())
    torch.set_flush_denormal(False)
    torch.manual_seed(0)
    np.random.seed(0)
    random.seed(0)
    yield
    torch.set_num_threads(threads)
    torch.set_flush_denormal(False)
    torch.random.set_rng_state(rng[0])
    np.random.set_state(rng[1])
    random.setstate(rng[2])


@pytest.fixture(scope="session")
def pretrained(tmp_path_factory):
    """A small lerobot-train SODP checkpoint shared by every fine-tune test of the session."""
    from helpers import build_pretrained_checkpoint

    return build_pretrained_checkpoint(tmp_path_factory.getbasetemp())
