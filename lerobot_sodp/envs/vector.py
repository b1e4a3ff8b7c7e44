"""Vectorising our single envs the way LeRobot does (same-step autoreset, forkserver for async)."""

from __future__ import annotations

import functools
import multiprocessing
import sys
import types
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode

if TYPE_CHECKING:
    from lerobot_sodp.envs.base import FinetuneEnvConfig

_FORKSERVER_PRELOAD: list[str] = []


def main_modules() -> list[str]:
    """The modules the program's main module runs on: the module itself when run with `python -m`, and where
    the objects of its globals come from.

    Every worker runs the parent's main module again (as `__mp_main__`) before it unpickles its env: for
    `lerobot-sodp-finetune` (`from lerobot_sodp.scripts.finetune import main`) that imports LeRobot's
    policies and configs in each worker, each with its own private copy. With these modules in the
    forkserver the re-run finds them already imported and shared (memory measured:
    docs/decisions/0007-env-worker-memory.md). (The
    forkserver's own `"__main__"` preload entry does not do this: CPython 3.12 never passes it the main
    path.)
    """
    main = sys.modules.get("__main__")
    if main is None:
        return []
    names = []
    spec_name = getattr(getattr(main, "__spec__", None), "name", None)
    if spec_name and spec_name != "__main__" and not spec_name.endswith(".__main__"):
        names.append(spec_name)
    for value in list(vars(main).values()):
        if isinstance(value, types.ModuleType):
            names.append(value.__name__)
        elif isinstance(value, (type, types.FunctionType, types.BuiltinFunctionType)):
            names.append(value.__module__)
    skip = {"__main__", "__mp_main__", "builtins"}
    return [n for n in dict.fromkeys(names) if isinstance(n, str) and n not in skip and _importable(n)]


def _importable(name: str) -> bool:
    """Loaded here through the import system (a module made at run time has no spec and might not import
    in the forkserver, whose failed preload would take every worker down)."""
    module = sys.modules.get(name)
    return module is not None and getattr(module, "__spec__", None) is not None


def preload_in_forkserver(modules: Sequence[str]) -> None:
    """Import `modules` (and the program's main module) once in the forkserver that async env workers fork
    from.

    Each worker otherwise imports torch, LeRobot and the simulator itself when it unpickles its env factory,
    into private memory; preloaded, those pages are shared copy-on-write (eval/bench_env_memory.py). Takes
    effect only before the process's forkserver starts, i.e. at its first async env; later calls add
    nothing to running workers but cost nothing.
    """
    wanted = [*main_modules(), *modules]
    _FORKSERVER_PRELOAD.extend(m for m in wanted if m not in _FORKSERVER_PRELOAD)
    multiprocessing.get_context("forkserver").set_forkserver_preload(list(_FORKSERVER_PRELOAD))


def make_vector_env(
    make_one: Callable[[], gym.Env] | Sequence[Callable[[], gym.Env]],
    n_envs: int,
    use_async: bool,
    preload: Sequence[str] = (),
) -> gym.vector.VectorEnv:
    """`make_one`: one factory for every env, or one per env (multi-task fine-tuning gives each env its
    task). `preload`: modules the workers need (see `preload_in_forkserver`)."""
    if n_envs < 1:
        raise ValueError(f"n_envs must be >= 1, got {n_envs}")
    fns = list(make_one) if isinstance(make_one, Sequence) else [make_one] * n_envs
    if len(fns) != n_envs:
        raise ValueError(f"{len(fns)} env factories for n_envs={n_envs}")
    if use_async:  # also for one env: its worker process keeps a crash out of the caller
        preload_in_forkserver(preload)
        return gym.vector.AsyncVectorEnv(fns, autoreset_mode=AutoresetMode.SAME_STEP, context="forkserver")
    return gym.vector.SyncVectorEnv(fns, autoreset_mode=AutoresetMode.SAME_STEP)


class UnfilmedEnv(gym.Wrapper):
    """An evaluation env whose episodes are not filmed: `render()` returns a black frame of the env's size
    without rendering. lerobot-eval films the first 10 episodes of every task, and on a CPU those renders
    cost most of an evaluation; `--env.video_episodes` keeps the real frames for a few."""

    def render(self):
        size = int(getattr(self.env.unwrapped, "render_size", 64))
        return np.zeros((size, size, 3), dtype=np.uint8)


def _eval_env(env_cfg: FinetuneEnvConfig, task: str, filmed: bool) -> gym.Env:
    env = env_cfg.make_single_env(task)
    return env if filmed else UnfilmedEnv(env)


def make_eval_envs(
    env_cfg: FinetuneEnvConfig, n_envs: int, use_async: bool
) -> dict[str, dict[int, gym.vector.VectorEnv]]:
    """{task_name: {0: VectorEnv}}, one group per task, as lerobot-eval expects for multi-task suites.

    Async groups start their worker processes only when first used (LeRobot's own lazy vector env, which
    lerobot-eval closes after each task): eagerly, `--env.task=mt50` would start 50 x n_envs workers at once.
    Env i of a group renders real frames only if i < `env_cfg.video_episodes` (None: all).
    """
    from lerobot.envs.utils import _LazyAsyncVectorEnv

    filmed = env_cfg.video_episodes
    out = {}
    for name in env_cfg.task_names():
        fns = [
            functools.partial(_eval_env, env_cfg, name, filmed is None or i < filmed) for i in range(n_envs)
        ]
        if use_async and n_envs > 1:
            preload_in_forkserver(env_cfg.worker_modules)
            out[name] = {0: _LazyAsyncVectorEnv(fns)}
        else:
            out[name] = {0: gym.vector.SyncVectorEnv(fns, autoreset_mode=AutoresetMode.SAME_STEP)}
    return out
