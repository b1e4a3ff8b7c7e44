"""The fine-tune loop (docs/method.md §3), read top to bottom: per iteration
rollout -> successes -> advantages -> update -> log / evaluate / save, each phase handed the run's parts it
reads (`FinetuneRun` owns them) and its output written back here.

Iterations first seed the target buffer (rollouts of the pre-trained planner with no planner update; the
critic, when there is one, is fitted on them), then fine-tune; every env step counts in `total_env_steps`,
seeding included (`seed_env_steps` says how many were seeding). The first `critic_warmup_iterations`
iterations of a run fit the critic only. Every iteration resets its envs with seeds derived from
(seed, rank, iteration) and runs `n_steps` chunks per env; episodes never span iterations, so a checkpoint
at an iteration boundary restores the run exactly (resume equivalence).
"""

from __future__ import annotations

import contextlib
import functools
import logging
import signal
import time
from pathlib import Path

import torch
from tqdm import tqdm

from lerobot_sodp.finetune import advantages as adv_lib
from lerobot_sodp.finetune import checkpoint, evaluation
from lerobot_sodp.finetune import rollout as rollout_lib
from lerobot_sodp.finetune.buffers import TaskTargetBuffers, episode_segments
from lerobot_sodp.finetune.metrics import plot_learning_curve
from lerobot_sodp.finetune.paths import LEARNING_CURVE, METRICS_CSV
from lerobot_sodp.finetune.run import FinetuneRun
from lerobot_sodp.finetune.storage import RolloutStorage
from lerobot_sodp.finetune.update import RegulariserData, update
from lerobot_sodp.finetune.wandb_log import WandbSink, film_episode, make_sink
from lerobot_sodp.progress import interactive

logger = logging.getLogger(__name__)


def train(run: FinetuneRun) -> Path | None:
    """Iterate until total_env_steps (or SIGINT/SIGTERM, which ends with a checkpoint of the last complete
    iteration); every row goes to metrics.csv, the log and, with --wandb.enable=true, wandb. Returns the
    last checkpoint folder (main process)."""
    ft, c = run.ft, run.counters
    resumed = run.resumed_from is not None
    sink = make_sink(run.cfg, run.output_dir, resumed, run.procs.is_main)
    previous = {s: signal.signal(s, stop_handler(run)) for s in (signal.SIGINT, signal.SIGTERM)}
    progress = tqdm(
        total=ft.total_env_steps, initial=min(c.env_steps, ft.total_env_steps), unit="step",
        desc="fine-tune", disable=not run.procs.is_main or not interactive(), dynamic_ncols=True,
    )  # fmt: skip
    try:
        if not resumed and ft.eval_freq >= 0:
            # The pre-trained planner's success: the learning curve's starting point (iteration 0).
            row = {"phase": "pretrained", "iteration": 0, "env_steps": 0}
            evaluate_and_record(run, row, sink, final=False, step=0)
        path = _loop(run, sink, progress)
    finally:
        progress.close()
        for s, handler in previous.items():
            signal.signal(s, handler)
        if sink is not None:
            sink.close()
    return path


def _loop(run: FinetuneRun, sink: WandbSink | None, progress: tqdm) -> Path | None:
    """The iterations, each recorded (and evaluated and saved when due), until the budget or a stop."""
    ft, c = run.ft, run.counters
    last_saved_iteration = c.iteration if run.resumed_from is not None else -1
    path, saved = run.resumed_from, run.resumed_from is not None
    while c.env_steps < ft.total_env_steps:
        try:
            row = iterate(run)
        except rollout_lib.RolloutInterruptedError:
            break
        done = c.env_steps >= ft.total_env_steps
        stop = run.procs.sum(float(run.stop_requested)) > 0
        trained = row["phase"] == "train"
        due_eval = trained and ft.eval_freq > 0 and c.train_iterations % ft.eval_freq == 0
        if due_eval or (done and ft.eval_freq >= 0):
            evaluate_and_record(run, row, sink, final=done, step=c.env_steps)
        elif run.procs.is_main:
            record(run, row, sink)
        if run.procs.is_main:
            progress.update(min(c.env_steps, ft.total_env_steps) - progress.n)
            progress.set_postfix(progress_postfix(row))
        due_save = trained and ft.save_freq > 0 and c.train_iterations % ft.save_freq == 0
        if due_save or done or stop:
            path, saved = save(run), True
            last_saved_iteration = c.iteration
            if sink is not None:
                sink.log_checkpoint(path)
        if stop:
            run.stop_requested = True
            break
    if run.stop_requested and last_saved_iteration != c.iteration:
        path, saved = save(run), True  # interrupted in a rollout: the last complete iteration
    if not saved:  # e.g. interrupted before the first iteration ended
        path = save(run)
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
    ft, c = run.ft, run.counters
    seeding = seeding_due(ft, c, run.target, run.tasks, run.procs)
    episodes = rollout(run)
    steps = run.procs.sum(int(run.storage.env_steps.sum()))
    if run.target is not None:
        add_successes(run.target, run.env_tasks, run.storage, ft.target_until_success)
    row: dict = {"phase": "seed" if seeding else "train"}
    if not seeding or run.learner.critic is not None:  # seeding rollouts fit the critic too
        advantages, returns, values = compute_advantages(run)
        # The first critic_warmup_iterations of the run (seeding or not) fit the critic alone.
        train_planner = not seeding and not (
            run.learner.critic is not None and c.iteration < ft.critic_warmup_iterations
        )
        row.update(update_step(run, advantages, returns, train_planner))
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
    row.update(episode_stats(run.procs, episodes))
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
        row.update(per_task_row(run.procs, run.tasks, run.env_tasks, run.target, episodes))
    return row


# ---- the phases, each handed the parts of the run it reads


def rollout(run: FinetuneRun) -> list[dict]:
    """The rollout phase into `run.storage`; the envs it ended on (restarted ones) become the run's."""
    seeds = rollout_lib.env_seeds(run.cfg.seed, run.procs.rank, run.counters.iteration, run.ft.n_envs)
    policy = rollout_lib.RolloutPolicy(run.chain, run.adapter, run.postprocessor)
    should_stop = (lambda: run.stop_requested) if run.procs.world == 1 else None
    try:
        out = rollout_lib.rollout(
            run.train_env, run.make_train_envs, seeds, policy, run.storage, run.counters,
            timeout=run.ft.env_timeout_s, max_restarts=run.ft.max_env_restarts, should_stop=should_stop,
        )  # fmt: skip
    except rollout_lib.RolloutInterruptedError as e:
        run.train_env = e.envs
        raise
    run.train_env = out.envs
    return out.episodes


def compute_advantages(run: FinetuneRun):
    """The advantage phase over `run.storage`: (advantages, returns, values)."""
    learner = run.learner
    values_of = None
    if learner.critic is not None:
        values_of = functools.partial(
            adv_lib.critic_values, learner.critic, learner.critic_keys, run.obs_shapes, run.device
        )
    return adv_lib.compute_advantages(
        run.storage, run.ft, run.task_envs, run.return_scaler, values_of, reduce_sum=run.procs.sum
    )


def regulariser_data(run: FinetuneRun) -> RegulariserData:
    return RegulariserData(run.target, run.reg_batch_size, run.pretrain_batches)


def update_step(run: FinetuneRun, advantages, returns, train_planner: bool = True) -> dict:
    """The update phase (in --finetune.update_threads threads); the inference weights follow it."""
    with update_threads(run.ft.update_threads):
        row, skipped = update(
            run.ft, run.chain, run.learner, regulariser_data(run), run.storage, advantages, returns,
            train_planner,
        )  # fmt: skip
    run.parts.sync_inference_weights()
    run.counters.skipped_updates += skipped
    row["skipped_updates"] = run.counters.skipped_updates
    return row


def evaluate(run: FinetuneRun, final: bool = False) -> dict[str, float]:
    """The evaluation phase (main process); the eval envs open at the first evaluation."""
    if run.eval_env is None:
        run.eval_env, run.eval_env_tasks = evaluation.open_eval_envs(run.make_env, run.tasks, run.ft)
    return evaluation.evaluate(
        run.eval_env, run.eval_env_tasks, run.policy, run.adapter, run.postprocessor, run.ft, run.cfg.seed,
        final=final,
    )  # fmt: skip


def save(run: FinetuneRun) -> Path | None:
    """The checkpoint phase at the run's env step (every process sends its state; the main process
    writes it and redraws the learning curve); returns the checkpoint folder on the main process."""
    c, procs = run.counters, run.procs
    when = f"at env step {c.env_steps}"
    if procs.check_weights_agree([*run.learner.planner_params, *run.learner.critic_params], when):
        logger.info(f"weights identical on {procs.world} processes {when}")
    states = procs.gather_objects(checkpoint.rank_state(c, run.target, run.return_scaler))
    path = None
    if procs.is_main:
        path = checkpoint.save_checkpoint(
            run.output_dir, c.env_steps, run.ft.total_env_steps, policy=run.policy,
            preprocessor=run.preprocessor, postprocessor=run.postprocessor, cfg=run.cfg,
            optimizers=run.learner.optimizers, frozen=run.chain.frozen, critic=run.learner.critic,
            rank_states=states,
        )  # fmt: skip
        curve = run.output_dir / LEARNING_CURVE
        plot_learning_curve(run.output_dir / METRICS_CSV, curve, title=", ".join(run.tasks))
        logger.info(f"Checkpoint {path}")
    procs.barrier()
    return path


# ---- the loop's own bookkeeping


def evaluate_and_record(run: FinetuneRun, row: dict, sink: WandbSink | None, final: bool, step: int) -> None:
    """Evaluate into `row` and record it (main process; the others wait), with a filmed episode to wandb."""
    if run.procs.is_main:
        row.update(evaluate(run, final=final))
        record(run, row, sink)
        if sink is not None:
            seed = evaluation.eval_seed(run.cfg.seed)
            frames = film_episode(run.env_cfg, run.tasks[0], run.policy, run.adapter, run.postprocessor, seed)
            sink.log_eval_video(frames, run.env_cfg.fps, step)
    run.procs.barrier()


def seeding_due(ft, counters, target: TaskTargetBuffers | None, tasks: list[str], procs) -> bool:
    """Seed while fewer than n_init_episodes per task ran, and on while some task's target buffer is still
    empty, up to max_init_episodes per task (n_init_episodes=0: no seeding). The tasks share the envs
    evenly, so per task is the total over the number of tasks. Decided on sums over processes, so all of
    them seed (or update) together."""
    if target is None or ft.n_init_episodes == 0:
        return False
    n_tasks = len(tasks)
    episodes = procs.sum(counters.local_seed_episodes)
    if episodes < ft.n_init_episodes * n_tasks:
        return True
    sizes = target.sizes()
    empty = any(procs.sum(sizes[t]) == 0 for t in tasks)
    return empty and episodes < ft.max_init_episodes * n_tasks


def add_successes(
    target: TaskTargetBuffers, env_tasks: list[str], storage: RolloutStorage, until_success: bool
) -> None:
    """Every successful episode (or successful part cut by the rollout's end) joins its task's target
    buffer, whole or up to its first successful chunk (`until_success`)."""
    for env, start, stop, success, _ in episode_segments(storage.dones, storage.chunk_success):
        if not success:
            continue
        if until_success:
            stop = start + int(storage.chunk_success[start:stop, env].nonzero()[0, 0]) + 1
        target.add_episode(
            env_tasks[env],
            {k: v[start:stop, env] for k, v in storage.obs.items()},
            storage.chains[start:stop, env, -1],
        )


def episode_stats(procs, episodes: list[dict]) -> dict:
    """The iteration's ended episodes, summed over processes: how many, their success rate, mean return."""
    n_done = procs.sum(len(episodes))
    n_success = procs.sum(sum(e["success"] for e in episodes))
    sum_return = procs.sum(sum(e["return"] for e in episodes))
    return {
        "episodes": int(n_done),
        "success_rate": n_success / n_done if n_done else float("nan"),
        "mean_return": sum_return / n_done if n_done else float("nan"),
    }


def per_task_row(procs, tasks: list[str], env_tasks: list[str], target, episodes: list[dict]) -> dict:
    """Each task's training success rate (summed over processes) and target buffer size."""
    row = {}
    sizes = target.sizes() if target is not None else {}
    for t in tasks:
        mine = [e for e in episodes if env_tasks[e["env"]] == t]
        n_done = procs.sum(len(mine))
        n_success = procs.sum(sum(e["success"] for e in mine))
        row[f"success_rate/{t}"] = n_success / n_done if n_done else float("nan")
        if target is not None:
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
