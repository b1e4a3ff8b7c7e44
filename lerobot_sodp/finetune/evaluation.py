"""Deterministic evaluation inside a fine-tune: the protocol of lerobot-eval (deterministic DDIM with the
inference weights, fixed noise per seed), so the learning curve's evaluations score what lerobot-eval
scores. `play_round` is the one episode loop, of the evaluations and of the filmed episode
(`wandb_log.py`).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from lerobot_sodp.envs.split_calls import SplitVectorEnv
from lerobot_sodp.finetune.config import FinetuneConfig
from lerobot_sodp.finetune.tasks import assign_tasks
from lerobot_sodp.policy_inputs import ObservationAdapter

# The evaluations' env seeds start this far above the run's --seed (`eval_seed`).
EVAL_SEED_OFFSET = 1_000_000


def eval_seed(seed: int) -> int:
    """The first env seed of every evaluation of a run with --seed=`seed` (and of its filmed episode), apart
    from the training rollouts' seeds."""
    return seed + EVAL_SEED_OFFSET


def chunk_noise(generator: torch.Generator, n_envs: int, config) -> torch.Tensor:
    """The initial DDIM noise of one chunk per env, drawn from the evaluation round's generator."""
    shape = (n_envs, config.horizon, config.action_feature.shape[0])
    return torch.randn(shape, generator=generator).to(config.device)


@torch.no_grad()
def play_round(
    vec: SplitVectorEnv,
    policy,
    adapter: ObservationAdapter,
    postprocessor,
    first_seed: int,
    timeout: float | None,
) -> list[tuple[int, bool, float]]:
    """One episode per env, env i reset with seed first_seed + i, the policy's chunks deterministic (the
    round's noise from a generator seeded with first_seed). Returns (env, success, return) per episode, in
    the order they ended."""
    n_envs = vec.num_envs
    raw, _ = vec.reset([first_seed + i for i in range(n_envs)], timeout)
    generator = torch.Generator().manual_seed(first_seed)
    active = np.ones(n_envs, dtype=bool)
    ended = []
    while active.any():
        policy.reset()
        chunk = policy.predict_action_chunk(adapter(raw), noise=chunk_noise(generator, n_envs, policy.config))
        raw, _, _, _, info = vec.step(postprocessor(chunk).cpu().numpy(), timeout)
        for e in np.flatnonzero(active & info["episode_done"]):
            ended.append((int(e), bool(info["episode_success"][e]), float(info["episode_return"][e])))
            active[e] = False
    return ended


def evaluate_policy(
    vec: SplitVectorEnv,
    policy,
    adapter: ObservationAdapter,
    postprocessor,
    n_episodes: int,
    seed: int,
    timeout: float | None,
    env_tasks: list[str] | None = None,
) -> dict[str, float]:
    """Deterministic DDIM (eta = --policy.ddim_eta, 0 by default; fixed noise per seed) with the inference
    weights, as lerobot-eval runs the policy. One episode per env per round; seeds seed, seed+1, ...

    `env_tasks[i]`: the task env i runs (None: one task). Rounds go on until every task has `n_episodes`;
    the overall rates are the mean over tasks, and with several tasks each task's rate is returned too
    (`eval_success_rate/<task>`)."""
    n_envs = vec.num_envs
    env_tasks = env_tasks or [""] * n_envs
    tasks = list(dict.fromkeys(env_tasks))
    successes: dict[str, list[bool]] = {t: [] for t in tasks}
    returns: dict[str, list[float]] = {t: [] for t in tasks}
    done = 0
    while min(len(v) for v in successes.values()) < n_episodes:
        for e, success, episode_return in play_round(
            vec, policy, adapter, postprocessor, seed + done, timeout
        ):
            successes[env_tasks[e]].append(success)
            returns[env_tasks[e]].append(episode_return)
        done += n_envs
    rate = {t: float(np.mean(successes[t][:n_episodes])) for t in tasks}
    mean_return = {t: float(np.mean(returns[t][:n_episodes])) for t in tasks}
    out = {"eval_success_rate": float(np.mean(list(rate.values()))),
           "eval_return": float(np.mean(list(mean_return.values())))}  # fmt: skip
    if len(tasks) > 1:
        out.update({f"eval_success_rate/{t}": r for t, r in rate.items()})
    return out


def open_eval_envs(
    make_env: Callable[[list[str]], object], tasks: list[str], ft: FinetuneConfig
) -> tuple[SplitVectorEnv, list[str]]:
    """The evaluation envs (the env config's own episode ends, as lerobot-eval runs them) and the task each
    runs: n_eval_envs per task, by default min(n_envs // n_tasks, n_eval_episodes), at least 1."""
    per_task = ft.n_eval_envs or max(1, min(ft.n_envs // len(tasks), ft.n_eval_episodes))
    env_tasks = assign_tasks(tasks, per_task * len(tasks))
    return SplitVectorEnv(make_env(env_tasks)), env_tasks


def evaluate(
    vec: SplitVectorEnv,
    env_tasks: list[str],
    policy,
    adapter: ObservationAdapter,
    postprocessor,
    ft: FinetuneConfig,
    seed: int,
    final: bool = False,
) -> dict[str, float]:
    """A run's evaluation from --seed=`seed`: n_eval_episodes per task during the run, final_eval_episodes
    at its end (the protocol of the README's lerobot-eval); `eval_episodes` says how many were scored."""
    episodes = (ft.final_eval_episodes or ft.n_eval_episodes) if final else ft.n_eval_episodes
    result = evaluate_policy(
        vec, policy, adapter, postprocessor, episodes, eval_seed(seed), ft.env_timeout_s, env_tasks=env_tasks
    )
    return {**result, "eval_episodes": episodes * len(set(env_tasks))}
