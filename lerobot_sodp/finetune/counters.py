"""Where a fine-tune run stands: one record, saved in every checkpoint and restored as one on resume."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields


@dataclass
class RunCounters:
    iteration: int = 0  # seeding + fine-tune iterations done
    train_iterations: int = 0  # fine-tune (not seeding) iterations done, critic warm-up included
    env_steps: int = 0  # every env step of the run, seeding included, summed over processes: the budget
    seed_env_steps: int = 0  # of env_steps, those of the target-buffer seeding
    seed_episodes: int = 0  # this process's seeding episodes
    env_restarts: int = 0  # crashed or hung env workers restarted
    skipped_updates: int = 0  # minibatch steps skipped for a non-finite loss or gradient

    def state_dict(self) -> dict[str, int]:
        return asdict(self)

    @classmethod
    def from_state_dict(cls, state: dict) -> RunCounters:
        names = {f.name for f in fields(cls)}
        missing = sorted(names - set(state))
        if missing:
            raise KeyError(f"saved run counters lack {missing}: the checkpoint is from another version")
        return cls(**{k: int(state[k]) for k in names})
