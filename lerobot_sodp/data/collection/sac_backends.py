"""The two SAC implementations the collector trains with, behind one constructor and one loader.

`sb3` is stable-baselines3's PyTorch SAC; `sbx` is Stable Baselines' JAX SAC (the same algorithm, API, replay
buffer and save format, with its update step compiled by XLA, which is what makes it faster on a CPU). Both
store transitions in SB3's `ReplayBuffer`, which bootstraps through time-limit truncations.
"""

from __future__ import annotations

import json
import os
import zipfile
from pathlib import Path

SAC_BACKENDS = ("sbx", "sb3")
XLA_ONE_THREAD = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


def limit_to_one_cpu_thread(backend: str) -> None:
    """Process-wide: run `backend`'s framework on one CPU thread, as one collector is meant to use one core
    (sb3: torch's intra-op thread count; sbx: XLA's CPU client without its per-core thread pool, which the
    environment variables set only before JAX starts its backend). Console scripts call it before
    training; library functions leave the process's settings alone."""
    check_backend(backend)
    if backend == "sb3":
        import torch

        torch.set_num_threads(1)
    else:
        os.environ.setdefault("JAX_PLATFORMS", "cpu")
        os.environ.setdefault("XLA_FLAGS", XLA_ONE_THREAD)


def check_backend(backend: str) -> str:
    if backend not in SAC_BACKENDS:
        raise ValueError(f"Unknown SAC backend {backend!r}; expected one of {SAC_BACKENDS}")
    return backend


def sac_class(backend: str):
    """The SAC class of `backend` (imports its framework; `limit_to_one_cpu_thread` pins its threads)."""
    if check_backend(backend) == "sb3":
        from stable_baselines3 import SAC
    else:
        from sbx import SAC
    return SAC


def model_backend(path: Path) -> str:
    """Which backend saved the SAC model zip at `path`, read from the policy class SB3's format records."""
    try:
        with zipfile.ZipFile(path) as archive:
            data = json.loads(archive.read("data"))
    except (OSError, KeyError, zipfile.BadZipFile, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a stable-baselines3/sbx model zip ({exc})") from exc
    module = data.get("policy_class", {}).get("__module__", "")
    for backend in SAC_BACKENDS:
        if module.split(".")[0] == {"sb3": "stable_baselines3", "sbx": "sbx"}[backend]:
            return backend
    raise ValueError(f"{path}: policy_class module {module!r} is neither stable_baselines3 nor sbx")


def load_sac(path: Path, env=None):
    """A saved SAC model of either backend, on the CPU."""
    return sac_class(model_backend(path)).load(str(path), env=env, device="cpu")
