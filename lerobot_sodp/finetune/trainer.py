"""The fine-tune loop (docs/method.md §3), read top to bottom: build the run, then per iteration
rollout -> successes -> advantages -> update -> log / evaluate / save.

Iterations first seed the target buffer (rollouts of the pre-trained planner with no planner update; the
critic, when there is one, is fitted on them), then fine-tune; every env step counts in `total_env_steps`,
seeding included (`seed_env_steps` says how many were seeding). The first `critic_warmup_iterations`
iterations of a run fit the critic only. Every iteration resets its envs with seeds derived from
(seed, rank, iteration) and runs `n_steps` chunks per env; episodes never span iterations, so a checkpoint
at an iteration boundary restores the run exactly (resume equivalence).
"""

from __future__ import annotations

import contextlib
import logging
import signal
import time
from pathlib import Path

import torch
from tqdm import tqdm

from lerobot_sodp.finetune import advantages as adv_lib
from lerobot_sodp.finetune.buffers import episode_segments
from lerobot_sodp.finetune.checkpoint import save_run
from lerobot_sodp.finetune.config import FinetunePipelineConfig
from lerobot_sodp.finetune.evaluation import evaluate
from lerobot_sodp.finetune.rollout import RolloutInterruptedError, rollout
from lerobot_sodp.finetune.run import FinetuneRun, build_run
from lerobot_sodp.finetune.storage import RolloutStorage
from lerobot_sodp.finetune.update import update
from lerobot_sodp.finetune.wandb_log import WandbSink, make_sink
from lerobot_sodp.progress import interactive

logger = logging.getLogger(__name__)


def finetune(cfg: FinetunePipelineConfig, accelerator=None) -> Path | None:
    """Build the run, fine-tune it to its budget (or a signal), close its envs; returns the last
    checkpoint folder (main process)."""
    run = build_run(cfg, accelerator)
    try:
        return train(run)
    finally:
        run.close()


def train(run: FinetuneRun) -> Path | None:
    """Iterate until total_env_steps (or SIGINT/SIGTERM, which ends with a checkpoint of the last complete
    iteration); every row goes to metrics.csv, the log and, with --wandb.enable=true, wandb."""
    ft, c = run.ft, run.counters
    sink = make_sink(run)
    resumed = run.resumed_from is not None
    previous = {s: signal.signal(s, stop_handler(run)) for s in (signal.SIGINT, signal.SIGTERM)}
    progress = tqdm(
        total=ft.total_env_steps, initial=min(c.env_steps, ft.total_env_steps), unit="step",
        desc="fine-tune", disable=not run.procs.is_main or not interactive(), dynamic_ncols=True,
    )  # fmt: skip
    last_saved_iteration = c.iteration if resumed else -1
    path, saved = run.resumed_from, resumed
    if not resumed and ft.eval_freq >= 0:
        # The pre-trained planner's success: the learning curve's starting point (iteration 0).
        if run.procs.is_main:
            record(run, {"phase": "pretrained", "iteration": 0, "env_steps": 0, **evaluate(run)}, sink)
            if sink is not None:
                sink.log_eval_video(run, 0)
        run.procs.barrier()
    try:
        while c.env_steps < ft.total_env_steps:
            try:
                row = iterate(run)
            except RolloutInterruptedError:
                break
            done = c.env_steps >= ft.total_env_steps
            stop = run.procs.sum(float(run.stop_requested)) > 0
            trained = row["phase"] == "train"
            due_eval = trained and ft.eval_freq > 0 and c.train_iterations % ft.eval_freq == 0
            if due_eval or (done and ft.eval_freq >= 0):
                if run.procs.is_main:
                    row.update(evaluate(run, final=done))
                run.procs.barrier()
            if run.procs.is_main:
                record(run, row, sink)
                if sink is not None and "eval_success_rate" in row:
                    sink.log_eval_video(run, c.env_steps)
                progress.update(min(c.env_steps, ft.total_env_steps) - progress.n)
                progress.set_postfix(progress_postfix(row))
            due_save = trained and ft.save_freq > 0 and c.train_iterations % ft.save_freq == 0
            if due_save or done or stop:
                path, saved = save_run(run), True
                last_saved_iteration = c.iteration
                if sink is not None:
                    sink.log_checkpoint(path)
            if stop:
                run.stop_requested = True
                break
        if run.stop_requested and last_saved_iteration != c.iteration:
            path, saved = save_run(run), True  # interrupted in a rollout: the last complete iteration
        if not saved:  # e.g. interrupted before the first iteration ended
            path = save_run(run)
    finally:
        progress.close()
        for s, handler in previous.items():
            signal.signal(s, handler)
        if sink is not None:
            sink.close()
    return path


def stop_handler(run: FinetuneRun):
    """A signal handler that asks the loop to stop after a final checkpoint."""

    def request_stop(signum, _frame) -> None:
        logger.warning(f"signal {signal.Signals(signum).name}: writing a final checkpoint, then stopping")
        run.stop_requested = True

    return request_stop


def iterate(run: FinetuneRun) -> dict:
    """One iteration (seeding or fine-tuning); returns its metrics row."""
    t0 = time.perf_counter()
    c = run.counters
    seeding = seeding_due(run)
    episodes = rollout(run)
    steps = run.procs.sum(int(run.storage.env_steps.sum()))
    if run.target is not None:
        add_successes(run, run.storage)
    row: dict = {"phase": "seed" if seeding else "train"}
    if not seeding or run.critic is not None:  # seeding rollouts fit the critic too
        advantages, returns, values = adv_lib.compute_advantages(run, run.storage)
        # The first critic_warmup_iterations of the run (seeding or not) fit the critic alone.
        train_planner = not seeding and not (
            run.critic is not None and c.iteration < run.ft.critic_warmup_iterations
        )
        with update_threads(run.ft.update_threads):
            row.update(update(run, run.storage, advantages, returns, train_planner))
        if values is not None:
            row["explained_variance"] = adv_lib.explained_variance(values.flatten(), returns.flatten())
        if run.return_scaler is not None:
            row["return_scale"] = run.return_scaler.std
    c.env_steps += int(steps)
    if seeding:
        c.local_seed_episodes += len(episodes)
        c.seed_env_steps += int(steps)
    else:
        c.train_iterations += 1
    c.iteration += 1
    row.update(episode_stats(run, episodes))
    row.update(
        iteration=c.iteration,
        env_steps=c.env_steps,
        seed_env_steps=c.seed_env_steps,
        mean_chunk_reward=float(run.storage.rewards.mean()),
        target_buffer_size=len(run.target) if run.target is not None else 0,
        target_buffer_episodes=run.target.n_episodes_added if run.target is not None else 0,
        env_restarts=c.env_restarts,
        skipped_updates=c.skipped_updates,
        env_steps_per_s=steps / (time.perf_counter() - t0),
    )
    if len(run.tasks) > 1:
        row.update(per_task_row(run, episodes))
    return row


def seeding_due(run: FinetuneRun) -> bool:
    """Seed while fewer than n_init_episodes per task ran, and on while some task's target buffer is still
    empty, up to max_init_episodes per task (n_init_episodes=0: no seeding). The tasks share the envs
    evenly, so per task is the total over the number of tasks. Decided on sums over processes, so all of
    them seed (or update) together."""
    ft, procs = run.ft, run.procs
    if run.target is None or ft.n_init_episodes == 0:
        return False
    n_tasks = len(run.tasks)
    episodes = procs.sum(run.counters.local_seed_episodes)
    if episodes < ft.n_init_episodes * n_tasks:
        return True
    sizes = run.target.sizes()
    empty = any(procs.sum(sizes[t]) == 0 for t in run.tasks)
    return empty and episodes < ft.max_init_episodes * n_tasks


def add_successes(run: FinetuneRun, storage: RolloutStorage) -> None:
    """Every successful episode (or successful part cut by the rollout's end) joins the target buffer,
    whole or up to its first successful chunk (`target_until_success`)."""
    for env, start, stop, success, _ in episode_segments(storage.dones, storage.chunk_success):
        if not success:
            continue
        if run.ft.target_until_success:
            stop = start + int(storage.chunk_success[start:stop, env].nonzero()[0, 0]) + 1
        run.target.add_episode(
            run.env_tasks[env],
            {k: v[start:stop, env] for k, v in storage.obs.items()},
            storage.chains[start:stop, env, -1],
        )


def episode_stats(run: FinetuneRun, episodes: list[dict]) -> dict:
    """The iteration's ended episodes, summed over processes: how many, their success rate, mean return."""
    n_done = run.procs.sum(len(episodes))
    n_success = run.procs.sum(sum(e["success"] for e in episodes))
    sum_return = run.procs.sum(sum(e["return"] for e in episodes))
    return {
        "episodes": int(n_done),
        "success_rate": n_success / n_done if n_done else float("nan"),
        "mean_return": sum_return / n_done if n_done else float("nan"),
    }


def per_task_row(run: FinetuneRun, episodes: list[dict]) -> dict:
    """Each task's training success rate (summed over processes) and target buffer size."""
    row = {}
    sizes = run.target.sizes() if run.target is not None else {}
    for t in run.tasks:
        mine = [e for e in episodes if run.env_tasks[e["env"]] == t]
        n_done = run.procs.sum(len(mine))
        n_success = run.procs.sum(sum(e["success"] for e in mine))
        row[f"success_rate/{t}"] = n_success / n_done if n_done else float("nan")
        if run.target is not None:
            row[f"target_buffer_size/{t}"] = sizes[t]
    return row


def record(run: FinetuneRun, row: dict, sink: WandbSink | None) -> None:
    """A metrics row to metrics.csv, the log and wandb (main process)."""
    run.metrics.append(row)
    logger.info(log_line(row))
    if sink is not None:
        sink.log_row(row, run.counters.env_steps)


def log_line(row: dict) -> str:
    """A metrics row as one log line; each success rate says how many episodes it is over."""
    counts = {"success_rate": row.get("episodes"), "eval_success_rate": row.get("eval_episodes")}
    parts = []
    for k, v in row.items():
        text = f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
        if counts.get(k) is not None:
            text += f" ({counts[k]} episodes)"
        parts.append(text)
    return " ".join(parts)


def progress_postfix(row: dict) -> dict:
    postfix = {"success": f"{row['success_rate']:.2f}", "phase": row["phase"]}
    if "eval_success_rate" in row:
        postfix["eval"] = f"{row['eval_success_rate']:.2f}"
    return postfix


@contextlib.contextmanager
def update_threads(n: int | None):
    """torch intra-op threads set to `n` inside the block (None: unchanged)."""
    before = torch.get_num_threads()
    if n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)
