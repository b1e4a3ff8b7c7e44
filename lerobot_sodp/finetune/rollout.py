"""The rollout phase: every env runs `n_steps` chunks sampled through the fine-tuned chain, recorded
into `RolloutStorage`; crashed or hung env workers are restarted and the rollout redone identically.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
import torch
from lerobot.envs.utils import preprocess_observation
from lerobot.utils.random_utils import get_rng_state, set_rng_state
from torch import Tensor

from lerobot_sodp.envs.split_calls import EnvGroups, EnvWorkerError
from lerobot_sodp.finetune.storage import RolloutStorage

if TYPE_CHECKING:
    from lerobot_sodp.finetune.run import FinetuneRun

logger = logging.getLogger(__name__)


class RolloutInterruptedError(Exception):
    """SIGINT/SIGTERM arrived during a rollout; the fine-tuner checkpoints the last completed iteration."""


class ObservationAdapter:
    """Env observation windows -> normalised LeRobot batches (B, T_o, ...), with LeRobot's key mapping and the
    checkpoint's own preprocessor (so fine-tuning sees exactly what lerobot-eval feeds the policy)."""

    def __init__(self, preprocessor, keys: list[str]):
        self.preprocessor, self.keys = preprocessor, keys

    def __call__(self, obs: dict[str, np.ndarray]) -> dict[str, Tensor]:
        batch = preprocess_observation(obs)
        missing = [k for k in self.keys if k not in batch]
        if missing:
            raise KeyError(
                f"env observations {sorted(obs)} map to {sorted(batch)}; the policy needs {missing}"
            )
        out = self.preprocessor({k: batch[k] for k in self.keys})
        return {k: out[k] for k in self.keys}


@torch.no_grad()
def collect(
    envs: EnvGroups,
    seeds: list[int],
    chain,
    adapter: ObservationAdapter,
    postprocessor,
    storage: RolloutStorage,
    timeout: float | None,
    should_stop: Callable[[], bool] | None = None,
) -> list[dict]:
    """Rollout phase: reset with `seeds`, run storage.n_steps chunks per env, fill `storage`.

    The groups are pipelined: group g's chunk t is sampled while the other groups' chunks are executing.
    Returns the episodes that ended in this rollout: [{"env", "success", "return", "length"}].
    """
    episodes: list[dict] = []
    for vec, sl in zip(envs.groups, envs.slices, strict=True):
        vec.reset_async(seeds[sl])
    obs = [adapter(vec.reset_wait(timeout)[0]) for vec in envs.groups]

    def finish(g: int, t: int) -> None:
        """Collect group g's chunk t from its workers."""
        raw, reward, _, _, info = envs.groups[g].step_wait(timeout)
        sl = envs.slices[g]
        storage.rewards[t, sl] = torch.as_tensor(reward, dtype=torch.float32)
        storage.terminated[t, sl] = torch.as_tensor(info["terminated"])
        storage.truncated[t, sl] = torch.as_tensor(info["truncated"])
        storage.chunk_success[t, sl] = torch.as_tensor(info["chunk_success"])
        storage.env_steps[t, sl] = torch.as_tensor(info["chunk_env_steps"])
        ended = np.flatnonzero(info["truncated"])
        if len(ended):  # the vector env's info also holds `_<key>` masks: drop them
            windows = {k: v[ended] for k, v in info["final_window"].items() if not k.startswith("_")}
            final = adapter(windows)
            for k in storage.final_obs:
                storage.final_obs[k][t, torch.as_tensor(sl.start + ended)] = final[k].cpu()
        for e in np.flatnonzero(info["episode_done"]):
            episodes.append(
                {
                    "env": sl.start + int(e),
                    "success": bool(info["episode_success"][e]),
                    "return": float(info["episode_return"][e]),
                    "length": int(info["episode_length"][e]),
                }
            )
        obs[g] = adapter(raw)

    in_flight = [False] * len(envs.groups)
    try:
        for t in range(storage.n_steps):
            for g, (vec, sl) in enumerate(zip(envs.groups, envs.slices, strict=True)):
                if should_stop is not None and should_stop():
                    raise RolloutInterruptedError
                if t > 0:
                    in_flight[g] = False
                    finish(g, t - 1)
                chains, log_probs = chain.sample(obs[g])
                actions = postprocessor(chains[:, -1, chain.sampler.executed])
                vec.step_async(actions.cpu().numpy())
                in_flight[g] = True
                for k in storage.obs:
                    storage.obs[k][t, sl] = obs[g][k].cpu()
                storage.chains[t, sl] = chains.cpu()
                storage.log_probs[t, sl] = log_probs.cpu()
        for g in range(len(envs.groups)):
            in_flight[g] = False
            finish(g, storage.n_steps - 1)
    except RolloutInterruptedError:
        for g in np.flatnonzero(in_flight):  # leave no step pending: the envs are reset next time
            with contextlib.suppress(EnvWorkerError):
                envs.groups[g].step_wait(timeout)
        raise
    for k in storage.next_obs:
        storage.next_obs[k] = torch.cat([o[k].cpu() for o in obs])
    return episodes


def rollout(run: FinetuneRun) -> list[dict]:
    """Fill `run.storage` from every training env; returns the episodes that ended. Env seeds derive from
    (seed, rank, iteration), so a redone rollout (after restarting crashed or hung workers) is identical."""
    ft = run.ft
    seeds = np.random.SeedSequence([run.cfg.seed, run.procs.rank, run.counters.iteration]).generate_state(
        ft.n_envs
    )
    rng = get_rng_state()
    while True:
        try:
            return collect(
                run.train_env,
                [int(s) for s in seeds],
                run.chain,
                run.adapter,
                run.postprocessor,
                run.storage,
                ft.env_timeout_s,
                should_stop=(lambda: run.stop_requested) if run.procs.world == 1 else None,
            )
        except RolloutInterruptedError:
            set_rng_state(rng)
            raise
        except EnvWorkerError as e:
            run.counters.env_restarts += 1
            run.train_env.close(terminate=True)  # the workers may already be gone
            if run.counters.env_restarts > ft.max_env_restarts:
                raise RuntimeError(
                    f"env workers failed {run.counters.env_restarts} times (--finetune.max_env_restarts="
                    f"{ft.max_env_restarts}); last error: {e}"
                ) from e
            logger.warning(f"env worker failure ({e}); restarting the envs and redoing the rollout")
            run.train_env = run.make_train_envs()
            set_rng_state(rng)
