"""Deterministic evaluation inside a fine-tune: the protocol of lerobot-eval (deterministic DDIM with the
inference weights, fixed noise per seed), so the learning curve's evaluations score what lerobot-eval
scores.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

from lerobot_sodp.envs.split_calls import SplitVectorEnv
from lerobot_sodp.finetune.rollout import ObservationAdapter
from lerobot_sodp.finetune.tasks import assign_tasks

if TYPE_CHECKING:
    from lerobot_sodp.finetune.run import FinetuneRun

# The evaluations' env seeds start this far above the run's --seed.
EVAL_SEED_OFFSET = 1_000_000


@torch.no_grad()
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
    cfg = policy.config
    n_envs = vec.num_envs
    env_tasks = env_tasks or [""] * n_envs
    tasks = list(dict.fromkeys(env_tasks))
    successes: dict[str, list[bool]] = {t: [] for t in tasks}
    returns: dict[str, list[float]] = {t: [] for t in tasks}
    done = 0
    while min(len(v) for v in successes.values()) < n_episodes:
        first = seed + done
        raw, _ = vec.reset([first + i for i in range(n_envs)], timeout)
        generator = torch.Generator().manual_seed(first)
        active = np.ones(n_envs, dtype=bool)
        while active.any():
            policy.reset()
            chunk = policy.predict_action_chunk(adapter(raw), noise=chunk_noise(generator, n_envs, cfg))
            raw, _, _, _, info = vec.step(postprocessor(chunk).cpu().numpy(), timeout)
            for e in np.flatnonzero(active & info["episode_done"]):
                successes[env_tasks[e]].append(bool(info["episode_success"][e]))
                returns[env_tasks[e]].append(float(info["episode_return"][e]))
                active[e] = False
        done += n_envs
    rate = {t: float(np.mean(successes[t][:n_episodes])) for t in tasks}
    mean_return = {t: float(np.mean(returns[t][:n_episodes])) for t in tasks}
    out = {"eval_success_rate": float(np.mean(list(rate.values()))),
           "eval_return": float(np.mean(list(mean_return.values())))}  # fmt: skip
    if len(tasks) > 1:
        out.update({f"eval_success_rate/{t}": r for t, r in rate.items()})
    return out


def chunk_noise(generator: torch.Generator, n_envs: int, config) -> torch.Tensor:
    """The initial DDIM noise of one chunk per env, drawn from the evaluation round's generator."""
    shape = (n_envs, config.horizon, config.action_feature.shape[0])
    return torch.randn(shape, generator=generator).to(config.device)


def evaluate(run: FinetuneRun, final: bool = False) -> dict[str, float]:
    """n_eval_episodes per task during the run, final_eval_episodes at its end (the protocol of the
    README's lerobot-eval); `eval_episodes` says how many were scored. The eval envs start at the first
    evaluation and run the env config's own episode ends, as lerobot-eval runs them."""
    ft = run.ft
    episodes = (ft.final_eval_episodes or ft.n_eval_episodes) if final else ft.n_eval_episodes
    if run.eval_env is None:
        per_task = ft.n_eval_envs or max(1, min(ft.n_envs // len(run.tasks), ft.n_eval_episodes))
        run.eval_env_tasks = assign_tasks(run.tasks, per_task * len(run.tasks))
        run.eval_env = SplitVectorEnv(run.make_env(run.eval_env_tasks))
    result = evaluate_policy(
        run.eval_env,
        run.policy,
        run.adapter,
        run.postprocessor,
        episodes,
        seed=run.cfg.seed + EVAL_SEED_OFFSET,
        timeout=ft.env_timeout_s,
        env_tasks=run.eval_env_tasks,
    )
    return {**result, "eval_episodes": episodes * len(run.tasks)}
