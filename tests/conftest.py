import os

# Set before any MuJoCo / Hub import: headless rendering through Mesa's EGL, and no network.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
os.environ.setdefault("WANDB_MODE", "disabled")


import pytest  # noqa: E402  (the environment above is set before anything imports MuJoCo or the Hub)


@pytest.fixture(scope="session")
def pretrained(tmp_path_factory):
    """A small lerobot-train SODP checkpoint shared by every fine-tune test of the session."""
    from helpers import build_pretrained_checkpoint

    return build_pretrained_checkpoint(tmp_path_factory.getbasetemp())
