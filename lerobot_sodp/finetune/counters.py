"""Where a fine-tune run stands: one record, saved in every checkpoint and restored as one on resume.

Every counter is the same on all processes (a sum over them, or counted alike everywhere) except the
`local_` ones, which count this process's own share.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

# Counters saved under another name by earlier checkpoints: old name -> current name.
RENAMED = {"seed_episodes": "local_seed_episodes"}


@dataclass
class RunCounters:
    iteration: int = 0  # seeding + fine-tune iterations done
    train_iterations: int = 0  # fine-tune (not seeding) iterations done, critic warm-up included
    env_steps: int = 0  # every env step of the run, seeding included, summed over processes: the budget
    seed_env_steps: int = 0  # of env_steps, those of the target-buffer seeding (summed over processes)
    local_seed_episodes: int = 0  # this process's own seeding episodes (not summed over processes)
    env_restarts: int = 0  # crashed or hung env workers restarted
    skipped_updates: int = 0  # minibatch steps skipped for a non-finite loss or gradient

    def state_dict(self) -> dict[str, int]:
        return asdict(self)

    @classmethod
    def from_state_dict(cls, state: dict) -> RunCounters:
        state = {RENAMED.get(k, k): v for k, v in state.items()}
        names = {f.name for f in fields(cls)}
        missing = sorted(names - set(state))
        if missing:
            raise KeyError(f"saved run counters lack {missing}: the checkpoint is from another version")
        return cls(**{k: int(state[k]) for k in names})
