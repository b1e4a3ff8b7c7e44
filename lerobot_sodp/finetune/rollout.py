"""The rollout phase: every env runs `n_steps` chunks sampled through the fine-tuned chain, recorded
into `RolloutStorage`; crashed or hung env workers are restarted and the rollout redone identically.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from lerobot.utils.random_utils import get_rng_state, set_rng_state

from lerobot_sodp.envs.split_calls import EnvGroups, EnvWorkerError
from lerobot_sodp.finetune.chain import FineTunedChain
from lerobot_sodp.finetune.counters import RunCounters
from lerobot_sodp.finetune.storage import RolloutStorage
from lerobot_sodp.policy_inputs import ObservationAdapter

logger = logging.getLogger(__name__)


class RolloutInterruptedError(Exception):
    """SIGINT/SIGTERM arrived during a rollout; the fine-tuner checkpoints the last completed iteration.
    `envs`: the training envs at that moment (new ones when crashed workers were restarted before it)."""

    def __init__(self, envs: EnvGroups | None = None):
        super().__init__("rollout interrupted")
        self.envs = envs


@dataclass(frozen=True)
class RolloutPolicy:
    """What samples the rollout's chunks: the chain, and the processors around it."""

    chain: FineTunedChain
    adapter: ObservationAdapter
    postprocessor: Callable


@dataclass
class Rollout:
    """A rollout's outcome: its ended episodes and the envs it ended on (new ones after a restart)."""

    episodes: list[dict]
    envs: EnvGroups


def env_seeds(seed: int, rank: int, iteration: int, n_envs: int) -> list[int]:
    """The envs' reset seeds of an iteration: derived from (seed, rank, iteration), so a redone rollout
    (and a resumed run's) is the same."""
    return [int(s) for s in np.random.SeedSequence([seed, rank, iteration]).generate_state(n_envs)]


def _record_chunk(storage: RolloutStorage, t: int, sl: slice, reward, info: dict, adapter) -> list[dict]:
    """A group's chunk t into storage (rewards, ends, the window a truncated episode ended on); returns the
    episodes that ended in it."""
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
    return [
        {
            "env": sl.start + int(e),
            "success": bool(info["episode_success"][e]),
            "return": float(info["episode_return"][e]),
            "length": int(info["episode_length"][e]),
        }
        for e in np.flatnonzero(info["episode_done"])
    ]


def _sample_and_send(vec, sl: slice, t: int, obs: dict, policy: RolloutPolicy, storage: RolloutStorage):
    """Sample a group's chunk t through the chain, send it to the group's workers and store it."""
    chains, log_probs = policy.chain.sample(obs)
    actions = policy.postprocessor(chains[:, -1, policy.chain.sampler.executed])
    vec.step_async(actions.cpu().numpy())
    for k in storage.obs:
        storage.obs[k][t, sl] = obs[k].cpu()
    storage.chains[t, sl] = chains.cpu()
    storage.log_probs[t, sl] = log_probs.cpu()


@torch.no_grad()
def collect(
    envs: EnvGroups,
    seeds: list[int],
    policy: RolloutPolicy,
    storage: RolloutStorage,
    timeout: float | None,
    should_stop: Callable[[], bool] | None = None,
) -> list[dict]:
    """Reset with `seeds`, run storage.n_steps chunks per env, fill `storage`.

    The groups are pipelined: group g's chunk t is sampled while the other groups' chunks are executing.
    Returns the episodes that ended in this rollout: [{"env", "success", "return", "length"}].
    """
    episodes: list[dict] = []
    for vec, sl in zip(envs.groups, envs.slices, strict=True):
        vec.reset_async(seeds[sl])
    obs = [policy.adapter(vec.reset_wait(timeout)[0]) for vec in envs.groups]
    in_flight = [False] * len(envs.groups)

    def finish(g: int, t: int) -> None:
        """Collect group g's chunk t from its workers."""
        in_flight[g] = False
        raw, reward, _, _, info = envs.groups[g].step_wait(timeout)
        episodes.extend(_record_chunk(storage, t, envs.slices[g], reward, info, policy.adapter))
        obs[g] = policy.adapter(raw)

    try:
        for t in range(storage.n_steps):
            for g, (vec, sl) in enumerate(zip(envs.groups, envs.slices, strict=True)):
                if should_stop is not None and should_stop():
                    raise RolloutInterruptedError
                if t > 0:
                    finish(g, t - 1)
                _sample_and_send(vec, sl, t, obs[g], policy, storage)
                in_flight[g] = True
        for g in range(len(envs.groups)):
            finish(g, storage.n_steps - 1)
    except RolloutInterruptedError:
        for g in np.flatnonzero(in_flight):  # leave no step pending: the envs are reset next time
            with contextlib.suppress(EnvWorkerError):
                envs.groups[g].step_wait(timeout)
        raise
    for k in storage.next_obs:
        storage.next_obs[k] = torch.cat([o[k].cpu() for o in obs])
    return episodes


def rollout(
    envs: EnvGroups,
    make_envs: Callable[[], EnvGroups],
    seeds: list[int],
    policy: RolloutPolicy,
    storage: RolloutStorage,
    counters: RunCounters,
    *,
    timeout: float | None,
    max_restarts: int = 0,
    should_stop: Callable[[], bool] | None = None,
) -> Rollout:
    """Fill `storage` from every env of `envs`. A crashed or hung worker closes the envs, `make_envs` opens
    new ones and the rollout is redone from the same seeds and RNG state, so it is identical; each restart
    counts in `counters.env_restarts`, and the run gives up after `max_restarts` of them in all."""
    rng = get_rng_state()
    while True:
        try:
            return Rollout(collect(envs, seeds, policy, storage, timeout, should_stop), envs)
        except RolloutInterruptedError as e:
            set_rng_state(rng)
            e.envs = envs
            raise
        except EnvWorkerError as e:
            counters.env_restarts += 1
            envs.close(terminate=True)  # the workers may already be gone
            if counters.env_restarts > max_restarts:
                raise RuntimeError(
                    f"env workers failed {counters.env_restarts} times (--finetune.max_env_restarts="
                    f"{max_restarts}); last error: {e}"
                ) from e
            logger.warning(f"env worker failure ({e}); restarting the envs and redoing the rollout")
            envs = make_envs()
            set_rng_state(rng)
