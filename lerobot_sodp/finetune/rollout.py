"""Vectorised rollouts with chain recording, and deterministic-DDIM evaluation.

Each env is wrapped in `ChunkEnv`, which executes a whole action chunk per call (one IPC round trip per chunk
in an AsyncVectorEnv) and returns the policy's observation window: the last T_o observations, padded at reset
by repeating the first one, exactly as `SODPPolicy.select_action`'s queues do. `ChunkEnv` also resets itself
at the end of an episode and reports the episode's outcome in `info` (terminated and truncated apart, with the
window the episode ended on, which a time-limit truncation bootstraps from), so every stored record is one
clean chunk.
"""

from __future__ import annotations

import contextlib
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from lerobot.envs.utils import preprocess_observation
from torch import Tensor

from lerobot_sodp.envs.vector import make_vector_env


class EnvWorkerError(RuntimeError):
    """An env worker died, hung past the timeout or raised: the trainer restarts the workers."""


class RolloutInterruptedError(Exception):
    """SIGINT/SIGTERM arrived during a rollout; the trainer checkpoints the last completed iteration."""


class ChunkEnv(gym.Wrapper):
    """One step = one executed chunk (n_action_steps, A); observations = the last n_obs_steps frames."""

    def __init__(self, env: gym.Env, n_obs_steps: int, n_action_steps: int):
        super().__init__(env)
        if not isinstance(env.observation_space, spaces.Dict):
            raise TypeError(f"ChunkEnv needs dict observations, got {type(env.observation_space).__name__}")
        self.n_obs_steps, self.n_action_steps = n_obs_steps, n_action_steps
        self.observation_space = spaces.Dict(
            {
                k: spaces.Box(
                    np.broadcast_to(s.low, (n_obs_steps, *s.shape)).astype(s.dtype),
                    np.broadcast_to(s.high, (n_obs_steps, *s.shape)).astype(s.dtype),
                    dtype=s.dtype,
                )
                for k, s in env.observation_space.spaces.items()
            }
        )
        inner = env.action_space
        self.action_space = spaces.Box(
            np.broadcast_to(inner.low, (n_action_steps, *inner.shape)).astype(inner.dtype),
            np.broadcast_to(inner.high, (n_action_steps, *inner.shape)).astype(inner.dtype),
            dtype=inner.dtype,
        )
        self._history: deque = deque(maxlen=n_obs_steps)
        self._episode_return, self._episode_length, self._episode_success = 0.0, 0, False

    def _window(self) -> dict[str, np.ndarray]:
        return {k: np.stack([o[k] for o in self._history]) for k in self._history[0]}

    def _start_episode(self, obs: dict) -> None:
        self._history.clear()
        self._history.extend([obs] * self.n_obs_steps)
        self._episode_return, self._episode_length, self._episode_success = 0.0, 0, False

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._start_episode(obs)
        window = self._window()
        return window, self._info(info, 0, False, False, False, window)

    def _info(
        self, info: dict, n: int, chunk_success: bool, terminated: bool, truncated: bool, final_window: dict
    ) -> dict:
        return {
            "is_success": bool(info.get("is_success", False)),
            "chunk_success": chunk_success,
            "chunk_env_steps": n,
            "terminated": terminated,
            "truncated": truncated and not terminated,
            "episode_done": terminated or truncated,
            "final_window": final_window,
            "episode_return": self._episode_return,
            "episode_success": self._episode_success,
            "episode_length": self._episode_length,
        }

    def step(self, chunk: np.ndarray):
        chunk = np.clip(
            np.asarray(chunk, dtype=np.float32), self.env.action_space.low, self.env.action_space.high
        )
        total, n, chunk_success, terminated, truncated, info = 0.0, 0, False, False, False, {}
        for action in chunk:
            obs, reward, terminated, truncated, info = self.env.step(action)
            n += 1
            total += float(reward)
            chunk_success = chunk_success or bool(info.get("is_success", False))
            self._history.append(obs)
            if terminated or truncated:
                break
        self._episode_return += total
        self._episode_length += n
        self._episode_success = self._episode_success or chunk_success
        final_window = self._window()
        out_info = self._info(info, n, chunk_success, bool(terminated), bool(truncated), final_window)
        if (
            terminated or truncated
        ):  # reset here: the vector env never auto-resets, records stay one chunk each
            obs, _ = self.env.reset()
            self._start_episode(obs)
            return self._window(), total, False, False, out_info
        return final_window, total, False, False, out_info


def make_chunk_vector_env(
    make_ones: list[Callable[[], gym.Env]],
    n_obs_steps: int,
    n_action_steps: int,
    use_async: bool,
    preload: tuple[str, ...] = (),
) -> gym.vector.VectorEnv:
    """One env per factory in `make_ones` (each env's own task in multi-task fine-tuning). `preload`: the
    env's worker modules (`EnvConfig.worker_modules`), imported once in the forkserver."""
    return make_vector_env(
        [_ChunkEnvFactory(make_one, n_obs_steps, n_action_steps) for make_one in make_ones],
        n_envs=len(make_ones),
        use_async=use_async,
        preload=(__name__, *preload),
    )


@dataclass
class _ChunkEnvFactory:
    """Picklable env factory for AsyncVectorEnv workers."""

    make_one: Callable[[], gym.Env]
    n_obs_steps: int
    n_action_steps: int

    def __call__(self) -> gym.Env:
        return ChunkEnv(self.make_one(), self.n_obs_steps, self.n_action_steps)


def vec_reset(vec: gym.vector.VectorEnv, seeds: list[int], timeout: float | None):
    vec_reset_async(vec, seeds)
    return vec_reset_wait(vec, timeout)


def vec_step(vec: gym.vector.VectorEnv, actions: np.ndarray, timeout: float | None):
    vec_step_async(vec, actions)
    return vec_step_wait(vec, timeout)


# Split calls (async envs step in their workers between the two; sync envs run everything in the wait call),
# each failure reported as EnvWorkerError so that the trainer restarts the workers.
@contextlib.contextmanager
def _as_worker_error(call: str):
    try:
        yield
    except Exception as e:
        raise EnvWorkerError(f"env {call} failed: {type(e).__name__}: {e}") from e


def vec_reset_async(vec: gym.vector.VectorEnv, seeds: list[int]) -> None:
    with _as_worker_error("reset"):
        if isinstance(vec, gym.vector.AsyncVectorEnv):
            vec.reset_async(seed=seeds)
        else:
            vec._sodp_pending = seeds


def vec_reset_wait(vec: gym.vector.VectorEnv, timeout: float | None):
    with _as_worker_error("reset"):
        if isinstance(vec, gym.vector.AsyncVectorEnv):
            return vec.reset_wait(timeout=timeout)
        return vec.reset(seed=vec.__dict__.pop("_sodp_pending"))


def vec_step_async(vec: gym.vector.VectorEnv, actions: np.ndarray) -> None:
    with _as_worker_error("step"):
        if isinstance(vec, gym.vector.AsyncVectorEnv):
            vec.step_async(actions)
        else:
            vec._sodp_pending = actions


def vec_step_wait(vec: gym.vector.VectorEnv, timeout: float | None):
    with _as_worker_error("step"):
        if isinstance(vec, gym.vector.AsyncVectorEnv):
            return vec.step_wait(timeout=timeout)
        return vec.step(vec.__dict__.pop("_sodp_pending"))


class EnvGroups:
    """The training envs as `n_groups` vector envs of near-equal size, stepped in turn.

    While one group's workers execute their chunks, the learner samples the next group's chunks, so a
    rollout tends to max(policy, env) rather than their sum when the envs leave a core free (its gain on
    the dev machine: eval/README.md). Env i of the rollout is env i - offset of its group.
    """

    def __init__(self, make_vec: Callable[[range], gym.vector.VectorEnv], n_envs: int, n_groups: int):
        """`make_vec(envs)`: the vector env of the rollout's envs `envs` (a range of env indices)."""
        n_groups = max(1, min(n_groups, n_envs))
        sizes = [n_envs // n_groups + (g < n_envs % n_groups) for g in range(n_groups)]
        starts = np.cumsum([0, *sizes[:-1]])
        self.slices = [slice(int(a), int(a) + n) for a, n in zip(starts, sizes, strict=True)]
        self.groups: list[gym.vector.VectorEnv] = []
        try:
            for sl in self.slices:
                self.groups.append(make_vec(range(sl.start, sl.stop)))
        except BaseException:
            self.close()
            raise
        self.num_envs = n_envs
        self.single_action_space = self.groups[0].single_action_space

    def close(self, terminate: bool = False) -> None:
        for vec in self.groups:
            with contextlib.suppress(Exception):  # closing dead workers must not mask the real error
                vec.close(terminate=terminate)
            vec.closed = True  # nothing left to close when it is garbage-collected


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


@dataclass
class RolloutStorage:
    """One iteration's on-policy data, allocated once. T = n_steps chunks per env, N = n_envs,
    S = chain steps."""

    obs: dict[str, Tensor]  # obs[k][T, N, T_o, ...] normalised observation windows
    chains: Tensor  # [T, N, S+1, H, A] denoising chains, chains[:, :, 0] = a^K, chains[:, :, -1] = a^0
    log_probs: Tensor  # [T, N, K'] old log-probs at the fine-tuned denoising steps
    rewards: Tensor  # [T, N] chunk reward: sum of env rewards over the executed steps
    terminated: Tensor  # [T, N] the episode truly ended during this chunk (the return stops)
    truncated: Tensor  # [T, N] the episode hit its time limit during this chunk (the return goes on)
    chunk_success: Tensor  # [T, N] some step of this chunk succeeded
    env_steps: Tensor  # [T, N] env steps executed by this chunk (< n_action_steps at episode ends)
    next_obs: dict[str, Tensor]  # next_obs[k][N, T_o, ...] windows after the last chunk (critic bootstrap)
    final_obs: dict[str, Tensor]  # final_obs[k][T, N, T_o, ...] the window a truncated episode ended on

    @classmethod
    def allocate(
        cls, n_steps: int, n_envs: int, obs_shapes: dict[str, tuple], chain_shape: tuple, n_ft_steps: int
    ) -> RolloutStorage:
        return cls(
            obs={k: torch.zeros((n_steps, n_envs, *s)) for k, s in obs_shapes.items()},
            chains=torch.zeros((n_steps, n_envs, *chain_shape)),
            log_probs=torch.zeros((n_steps, n_envs, n_ft_steps)),
            rewards=torch.zeros((n_steps, n_envs)),
            terminated=torch.zeros((n_steps, n_envs), dtype=torch.bool),
            truncated=torch.zeros((n_steps, n_envs), dtype=torch.bool),
            chunk_success=torch.zeros((n_steps, n_envs), dtype=torch.bool),
            env_steps=torch.zeros((n_steps, n_envs), dtype=torch.long),
            next_obs={k: torch.zeros((n_envs, *s)) for k, s in obs_shapes.items()},
            final_obs={k: torch.zeros((n_steps, n_envs, *s)) for k, s in obs_shapes.items()},
        )

    @property
    def n_steps(self) -> int:
        return self.rewards.shape[0]

    @property
    def dones(self) -> Tensor:
        """[T, N] the episode ended during this chunk, either way."""
        return self.terminated | self.truncated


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
    cfg = chain.model.config
    episodes: list[dict] = []
    for vec, sl in zip(envs.groups, envs.slices, strict=True):
        vec_reset_async(vec, seeds[sl])
    obs = [adapter(vec_reset_wait(vec, timeout)[0]) for vec in envs.groups]

    def finish(g: int, t: int) -> None:
        """Collect group g's chunk t from its workers."""
        raw, reward, _, _, info = vec_step_wait(envs.groups[g], timeout)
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
                actions = postprocessor(chains[:, -1, cfg.executed_slice])
                vec_step_async(vec, actions.cpu().numpy())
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
                vec_step_wait(envs.groups[g], timeout)
        raise
    for k in storage.next_obs:
        storage.next_obs[k] = torch.cat([o[k].cpu() for o in obs])
    return episodes


@torch.no_grad()
def evaluate(
    vec: gym.vector.VectorEnv,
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
    shape = (cfg.horizon, cfg.action_feature.shape[0])
    successes: dict[str, list[bool]] = {t: [] for t in tasks}
    returns: dict[str, list[float]] = {t: [] for t in tasks}
    done = 0
    while min(len(v) for v in successes.values()) < n_episodes:
        first = seed + done
        raw, _ = vec_reset(vec, [first + i for i in range(n_envs)], timeout)
        generator = torch.Generator().manual_seed(first)
        active = np.ones(n_envs, dtype=bool)
        while active.any():
            policy.reset()
            noise = torch.randn((n_envs, *shape), generator=generator).to(policy.config.device)
            chunk = policy.predict_action_chunk(adapter(raw), noise=noise)
            raw, _, _, _, info = vec_step(vec, postprocessor(chunk).cpu().numpy(), timeout)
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
