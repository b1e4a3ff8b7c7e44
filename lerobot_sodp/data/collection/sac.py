"""SAC training that keeps every transition it saw: the sub-optimal experience SODP pre-trains on.

One recording path for both backends (`sac_backends`): `FlatStateEnv` sits between the env and SAC and
appends each transition, in order, with its success flag. Training runs in segments between checkpoints and
learning-curve points; a checkpoint (model, SAC's replay buffer, the recorded transitions, the curve) is a
folder written whole and renamed into place, so a run killed at any moment resumes from the last one and
the final buffer holds every transition exactly once.

Outputs in `out_dir`: `<task>.npz` (flat layout), `<task>_sac.zip` (the model), `<task>_sac.json` (the
backend, settings and gradient updates of the run), `<task>_curve.json` (with `eval_every`) and optionally
`<task>_replay_buffer.pkl`. They land as one set (`staging.land`): staged whole, committed by one rename,
moved into place with the buffer last; the checkpoints go only after that, and a call that finds a set
stopped halfway moves the rest first.
"""

from __future__ import annotations

import json
import logging
import shutil
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np

from lerobot_sodp.cli_errors import ExistingOutputError, UsageError
from lerobot_sodp.data.collection.sac_backends import sac_class
from lerobot_sodp.data.collection.sac_policy_eval import evaluate_actor
from lerobot_sodp.data.writing.staging import (
    finish_landing,
    land,
    landing_dir,
    remove_stale_staging,
    remove_stale_staging_in,
    staging_dir,
)
from lerobot_sodp.outputs import refuse_existing
from lerobot_sodp.progress import progress as progress_bar

logger = logging.getLogger(__name__)

BUFFER_KEYS = ("observations", "actions", "rewards", "dones", "success")


class FlatStateEnv(gym.Env):
    """Flat-Box view of one of our envs for SAC (obs = `state_vector()`), recording every transition in
    insertion order: the flat replay-buffer layout, with success flags SB3's buffer does not keep."""

    def __init__(self, env: gym.Env):
        self.env = env
        if not hasattr(env, "state_vector"):
            raise TypeError(f"{type(env).__name__} has no state_vector(); SAC needs a flat state")
        dim = int(np.asarray(env.state_vector()).shape[0])
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(dim,), dtype=np.float32)
        self.action_space = env.action_space
        self.record: dict[str, list] = {key: [] for key in BUFFER_KEYS}
        self._obs = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        _, info = self.env.reset(seed=seed, options=options)
        self._obs = np.asarray(self.env.state_vector(), dtype=np.float32)
        return self._obs.copy(), info

    def step(self, action):
        _, reward, terminated, truncated, info = self.env.step(action)
        rec = self.record
        rec["observations"].append(self._obs)
        rec["actions"].append(np.asarray(action, dtype=np.float32))
        rec["rewards"].append(np.float32(reward))
        rec["dones"].append(bool(terminated or truncated))
        rec["success"].append(bool(info.get("is_success", False)))
        self._obs = np.asarray(self.env.state_vector(), dtype=np.float32)
        return self._obs.copy(), reward, terminated, truncated, info

    def buffer(self) -> dict[str, np.ndarray]:
        """The recorded transitions as flat-layout arrays."""
        rec = self.record
        return {
            "observations": np.stack(rec["observations"]).astype(np.float32),
            "actions": np.stack(rec["actions"]).astype(np.float32),
            "rewards": np.asarray(rec["rewards"], dtype=np.float32),
            "dones": np.asarray(rec["dones"], dtype=np.float32),
            "success": np.asarray(rec["success"], dtype=np.float32),
        }

    def restore(self, buffer: dict[str, np.ndarray]) -> None:
        """Continue recording after the transitions of a checkpoint's `buffer()`."""
        self.record = {
            "observations": list(buffer["observations"]),
            "actions": list(buffer["actions"]),
            "rewards": list(buffer["rewards"]),
            "dones": [bool(d) for d in buffer["dones"]],
            "success": [bool(s) for s in buffer["success"]],
        }

    def close(self):
        self.env.close()


@dataclass(frozen=True)
class SACSettings:
    """What a SAC run learns with; a resumed run must use the same."""

    backend: str = "sbx"
    train_freq: int = 2
    gradient_steps: int = 1
    learning_starts: int = 1000
    batch_size: int = 256
    learning_rate: float = 3e-4
    net_arch: tuple[int, ...] = (256, 256)
    gamma: float = 0.99


@dataclass(frozen=True)
class RunSchedule:
    """When a run stops to checkpoint or to score its actor (0 = never)."""

    checkpoint_every: int = 0
    eval_every: int = 0
    eval_episodes: int = 10
    eval_seed: int = 100_000


def segment_ends(steps: int, schedule: RunSchedule, start: int = 0) -> list[int]:
    """Env-step counts after `start` where training pauses: each checkpoint, each curve point, the end."""
    ends = {steps}
    for every in (schedule.checkpoint_every, schedule.eval_every):
        if every > 0:
            ends.update(range(every, steps, every))
    return sorted(e for e in ends if e > start)


def _json_settings(settings: SACSettings) -> dict:
    return {**asdict(settings), "net_arch": list(settings.net_arch)}


def _new_model(flat: FlatStateEnv, settings: SACSettings, steps: int, seed: int):
    return sac_class(settings.backend)(
        "MlpPolicy",
        flat,
        learning_starts=min(settings.learning_starts, steps),
        batch_size=settings.batch_size,
        learning_rate=settings.learning_rate,
        gamma=settings.gamma,
        train_freq=settings.train_freq,
        gradient_steps=settings.gradient_steps,
        buffer_size=max(steps, 1),
        policy_kwargs={"net_arch": list(settings.net_arch)},
        seed=seed,
        device="cpu",
        verbose=0,
    )


def _quiet(model) -> None:
    """No log outputs: SB3's default logger would create an empty SB3-<date> folder in /tmp on every run."""
    from stable_baselines3.common.logger import Logger

    model.set_logger(Logger(folder=None, output_formats=[]))


# ---- checkpoints: <out_dir>/<task>_checkpoints/step_<n>/{model.zip, replay_buffer.pkl, transitions.npz,
# state.json}, each folder staged and renamed into place, older ones removed after the rename.
def checkpoint_root(out_dir: Path, task: str) -> Path:
    return Path(out_dir) / f"{task}_checkpoints"


def latest_checkpoint(root: Path) -> Path | None:
    """The newest complete checkpoint folder (a renamed folder is whole), or None."""
    found = sorted(root.glob("step_*")) if root.is_dir() else []
    return found[-1] if found else None


def write_checkpoint(root: Path, model, flat: FlatStateEnv, state: dict) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    remove_stale_staging_in(root)
    target = root / f"step_{model.num_timesteps:09d}"
    tmp = staging_dir(target)
    tmp.mkdir()
    try:
        model.save(tmp / "model.zip")
        model.save_replay_buffer(tmp / "replay_buffer.pkl")
        np.savez(tmp / "transitions.npz", **flat.buffer())
        (tmp / "state.json").write_text(json.dumps(state, indent=1) + "\n")
        tmp.rename(target)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    for old in root.glob("step_*"):
        if old != target:
            shutil.rmtree(old, ignore_errors=True)
    return target


def end_episode_here(model, flat: FlatStateEnv, seed: int) -> None:
    """Close the running episode as a time-limit truncation (bootstrapped) and seed the next reset from the
    step count, so that the segment after a checkpoint starts the same fresh episode whether or not the
    process was restarted in between."""
    if flat.record["dones"] and not flat.record["dones"][-1]:
        buffer = model.replay_buffer
        last = (buffer.pos - 1) % buffer.buffer_size
        buffer.dones[last] = 1.0
        buffer.timeouts[last] = 1.0
        flat.record["dones"][-1] = True
    model._last_obs = None  # the next learn() resets the env
    model.env.seed(seed + model.num_timesteps)


def _resume(ckpt: Path, flat: FlatStateEnv, settings: SACSettings, seed: int):
    state = json.loads((ckpt / "state.json").read_text())
    ends_at_success = getattr(flat.env.unwrapped, "terminate_on_success", None)
    saved = {**state["settings"], **{k: state[k] for k in ("seed", "terminate_on_success")}}
    wanted = {**_json_settings(settings), "seed": seed, "terminate_on_success": ends_at_success}
    differ = sorted(k for k in wanted if saved.get(k) != wanted[k])
    if differ:
        raise UsageError(
            f"{ckpt}: the checkpoint was made with "
            + ", ".join(f"{k}={saved.get(k)!r}" for k in differ)
            + "; resume with the same settings ("
            + ", ".join(f"{k}={wanted[k]!r}" for k in differ)
            + " given) or pass --overwrite=true to start over"
        )
    model = sac_class(settings.backend).load(str(ckpt / "model.zip"), env=flat, device="cpu")
    model.load_replay_buffer(ckpt / "replay_buffer.pkl")
    with np.load(ckpt / "transitions.npz") as saved_buffer:
        flat.restore({k: saved_buffer[k] for k in saved_buffer.files})
    if len(flat.record["dones"]) != model.num_timesteps:
        raise ValueError(
            f"{ckpt}: transitions.npz holds {len(flat.record['dones'])} transitions, model.zip "
            f"{model.num_timesteps} env steps"
        )
    model._last_obs = None
    return model, state["curve"], state["resumed_at"]


def output_names(task: str, schedule: RunSchedule, save_sb3_buffer: bool) -> list[str]:
    """The files a finished run writes into `out_dir`, its buffer first."""
    names = [f"{task}.npz", f"{task}_sac.zip", f"{task}_sac.json"]
    if schedule.eval_every:
        names.append(f"{task}_curve.json")
    if save_sb3_buffer:
        names.append(f"{task}_replay_buffer.pkl")
    return names


def train_sac(
    env: gym.Env,
    task: str,
    out_dir: Path,
    *,
    steps: int,
    seed: int,
    settings: SACSettings = SACSettings(),
    schedule: RunSchedule = RunSchedule(),
    make_eval_env: Callable[[], gym.Env] | None = None,
    resume: bool = False,
    save_sb3_buffer: bool = False,
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Train SAC on `env` for `steps` env steps; write `<task>.npz` (every transition SAC saw, in order),
    the model and the run's record into `out_dir` (see the module docstring); return the buffer's path."""
    out_dir = Path(out_dir)
    _finish_a_stopped_landing(out_dir, task)
    names = output_names(task, schedule, save_sb3_buffer)
    refuse_existing([out_dir / name for name in names], overwrite=overwrite)
    ckpt_root = checkpoint_root(out_dir, task)
    ckpt = _checkpoint_to_resume(ckpt_root, resume, overwrite)
    if schedule.eval_every and make_eval_env is None:
        raise ValueError("eval_every needs make_eval_env")

    flat = FlatStateEnv(env)
    model, state = _start(flat, ckpt, task, steps, seed, settings, schedule)
    bar = progress_bar(total=steps, desc=f"SAC {task}", unit="step", disable=not progress)
    if model.num_timesteps:
        bar.update(model.num_timesteps)
    callback = _bar_callback(bar, flat)
    fresh = ckpt is None
    for end in segment_ends(steps, schedule, start=model.num_timesteps):
        learn_exactly(model, end - model.num_timesteps, fresh, callback)
        fresh = False
        if schedule.eval_every and end % schedule.eval_every == 0:
            state["curve"].append(_curve_point(model, make_eval_env, schedule))
            bar.set_postfix(eval_success=f"{state['curve'][-1]['success_rate']:.2f}")
        if schedule.checkpoint_every and end % schedule.checkpoint_every == 0 and end < steps:
            end_episode_here(model, flat, seed)
            write_checkpoint(ckpt_root, model, flat, state)
    bar.close()
    _write_outputs(model, flat, out_dir, task, names, state)
    shutil.rmtree(ckpt_root, ignore_errors=True)
    flat.close()
    return out_dir / names[0]


def _finish_a_stopped_landing(out_dir: Path, task: str) -> None:
    """Outputs of a finished run whose process stopped while moving them into place: moved the rest of
    the way, its checkpoints removed, as the run itself would have done."""
    if finish_landing(landing_dir(out_dir / task), f"{task}.npz"):
        logger.info(f"Moved the outputs of a finished SAC {task} run into place (it stopped while moving)")
        shutil.rmtree(checkpoint_root(out_dir, task), ignore_errors=True)


def _checkpoint_to_resume(ckpt_root: Path, resume: bool, overwrite: bool) -> Path | None:
    """The checkpoint a run continues from: the latest with --resume=true; an unfinished run's checkpoints
    are refused without a flag and removed with --overwrite=true."""
    ckpt = latest_checkpoint(ckpt_root)
    if ckpt is None or resume:
        return ckpt
    if not overwrite:
        raise ExistingOutputError(
            f"{ckpt} is a checkpoint of an unfinished run; pass --resume=true to continue it or "
            "--overwrite=true to start over"
        )
    shutil.rmtree(ckpt_root)
    return None


def _start(
    flat: FlatStateEnv,
    ckpt: Path | None,
    task: str,
    steps: int,
    seed: int,
    settings: SACSettings,
    schedule: RunSchedule,
) -> tuple:
    """A new model, or the checkpoint's; and the run's state (what a checkpoint saves, curve included)."""
    resumed_at: list[int] = []
    if ckpt is not None:
        model, curve, resumed_at = _resume(ckpt, flat, settings, seed)
        resumed_at.append(int(model.num_timesteps))
        model.env.seed(seed + model.num_timesteps)  # as end_episode_here did before the checkpoint
        logger.info(f"Resuming SAC {task} from {ckpt} ({model.num_timesteps} of {steps} env steps)")
    else:
        model, curve = _new_model(flat, settings, steps, seed), []
    if model.num_timesteps > steps:
        raise UsageError(f"{ckpt} is at {model.num_timesteps} env steps, past --sac.steps={steps}")
    _quiet(model)
    state = {
        "task": task,
        "seed": seed,
        "steps": steps,
        "settings": _json_settings(settings),
        "terminate_on_success": getattr(flat.env.unwrapped, "terminate_on_success", None),
        "schedule": asdict(schedule),
        "curve": curve,
        "resumed_at": resumed_at,
    }
    return model, state


def learn_exactly(model, steps: int, reset: bool, callback) -> None:
    """`steps` more env steps of training, not one more: SAC collects `train_freq` env steps between gradient
    phases, so a remainder runs as one shorter phase."""
    from stable_baselines3.common.type_aliases import TrainFreq, TrainFrequencyUnit

    freq = model.train_freq
    whole = steps - steps % freq.frequency
    if whole:
        model.learn(total_timesteps=whole, reset_num_timesteps=reset, callback=callback)
        reset = False
    if whole < steps:
        model.train_freq = TrainFreq(steps - whole, TrainFrequencyUnit.STEP)
        try:
            model.learn(total_timesteps=steps - whole, reset_num_timesteps=reset, callback=callback)
        finally:
            model.train_freq = freq


def _bar_callback(bar, flat: FlatStateEnv):
    from stable_baselines3.common.callbacks import BaseCallback

    class _Bar(BaseCallback):
        def _on_step(self) -> bool:
            bar.update(1)
            if self.num_timesteps % 500 == 0:
                bar.set_postfix(success_rate=f"{np.mean(flat.record['success'][-500:]):.2f}")
            return True

    return _Bar()


def _curve_point(model, make_eval_env: Callable[[], gym.Env], schedule: RunSchedule) -> dict:
    env = make_eval_env()
    try:
        scores = evaluate_actor(model, env, schedule.eval_episodes, schedule.eval_seed)
    finally:
        env.close()
    scores.pop("episode_lengths")
    return {"env_steps": int(model.num_timesteps), **scores}


def _write_outputs(model, flat: FlatStateEnv, out_dir: Path, task: str, names: list[str], state: dict):
    """Write every output into a staging folder, then land them together (`staging.land`): a run stopped
    before that leaves the previous outputs and its checkpoint as they were; one stopped after it has
    them moved into place by the next call."""
    out_dir.mkdir(parents=True, exist_ok=True)
    remove_stale_staging(out_dir / task)
    tmp = staging_dir(out_dir / task)
    tmp.mkdir()
    try:
        _stage_outputs(tmp, model, flat, task, names, state)
        land(tmp, landing_dir(out_dir / task), last=names[0])
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _stage_outputs(tmp: Path, model, flat: FlatStateEnv, task: str, names: list[str], state: dict) -> None:
    record = {
        **{k: v for k, v in state.items() if k != "curve"},
        "env_steps": int(model.num_timesteps),
        "gradient_updates": int(model._n_updates),
        "model_class": f"{type(model).__module__}.{type(model).__name__}",
    }
    np.savez(tmp / f"{task}.npz", **flat.buffer())
    model.save(tmp / f"{task}_sac.zip")
    (tmp / f"{task}_sac.json").write_text(json.dumps(record, indent=1) + "\n")
    if f"{task}_curve.json" in names:
        sched = state["schedule"]
        curve = {"task": task, "episodes": sched["eval_episodes"], "first_seed": sched["eval_seed"],
                 "deterministic": True, "points": state["curve"]}  # fmt: skip
        (tmp / f"{task}_curve.json").write_text(json.dumps(curve, indent=1) + "\n")
    if f"{task}_replay_buffer.pkl" in names:
        model.save_replay_buffer(tmp / f"{task}_replay_buffer.pkl")
