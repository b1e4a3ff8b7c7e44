"""A SAC run's outputs land as one set: staged whole, committed by one rename of the staging folder, then
moved into place; a run stopped before the commit leaves the previous outputs and its checkpoint, one
stopped after it is finished by the next call."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

from lerobot_sodp.cli_errors import ExistingOutputError
from lerobot_sodp.data.collection.sac import RunSchedule, SACSettings, train_sac
from lerobot_sodp.data.writing.staging import finish_landing, landing_dir
from lerobot_sodp.envs.metaworld_config import MetaworldStateEnvConfig

TASK, STEPS, EVERY = "reach-v3", 200, 100
# No gradient update (learning starts at the end): the run is the env and the recording only.
SETTINGS = SACSettings(backend="sb3", train_freq=1, learning_starts=STEPS, batch_size=32, net_arch=(32, 32))
OUTPUTS = [f"{TASK}.npz", f"{TASK}_sac.json", f"{TASK}_sac.zip"]


class Stopped(BaseException):
    """Stands for a kill: no `except Exception` of the code under test catches it."""


def run(out: Path, seed: int, **kwargs) -> Path:
    env = MetaworldStateEnvConfig(task=TASK).make_single_env(terminate_on_success=False)
    schedule = RunSchedule(checkpoint_every=EVERY)
    return train_sac(env, TASK, out, steps=STEPS, seed=seed, settings=SETTINGS, schedule=schedule,
                     progress=False, **kwargs)  # fmt: skip


def contents(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


def test_a_failure_while_staging_leaves_the_previous_outputs_and_the_checkpoint(tmp_path, monkeypatch):
    out = tmp_path / "sac"
    run(out, seed=0)
    before = contents(out)
    assert sorted(before) == OUTPUTS

    def disk_full(self, path):
        if Path(path).name.endswith("_replay_buffer.pkl"):  # the output's pickle, not the checkpoint's
            raise OSError(28, "No space left on device")
        return real_save(self, path)

    real_save = OffPolicyAlgorithm.save_replay_buffer
    monkeypatch.setattr(OffPolicyAlgorithm, "save_replay_buffer", disk_full)
    with pytest.raises(OSError, match="No space left"):
        run(out, seed=1, overwrite=True, save_sb3_buffer=True)
    # every other output was staged already; none of them reached the folder, nothing is left half-done
    assert contents(out) == before
    assert sorted(p.name for p in out.iterdir()) == [*OUTPUTS[:1], f"{TASK}_checkpoints", *OUTPUTS[1:]]
    assert [p.name for p in (out / f"{TASK}_checkpoints").iterdir()] == [f"step_{EVERY:09d}"]

    monkeypatch.setattr(OffPolicyAlgorithm, "save_replay_buffer", real_save)
    run(out, seed=1, overwrite=True, save_sb3_buffer=True, resume=True)
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted([*OUTPUTS, f"{TASK}_replay_buffer.pkl"])  # no checkpoint, no staging left
    record = json.loads((out / f"{TASK}_sac.json").read_text())
    assert record["seed"] == 1 and record["resumed_at"] == [EVERY]


def test_a_run_stopped_while_its_outputs_move_is_finished_by_the_next_call(tmp_path, monkeypatch):
    out = tmp_path / "sac"
    run(out, seed=0)
    old = contents(out)
    landing = landing_dir(out / TASK)
    staged: dict[str, bytes] = {}
    real_replace = Path.replace

    def stop_after_the_first_move(self, target):
        if not staged:
            staged.update(contents(self.parent))  # the committed set, before anything of it moved
            return real_replace(self, target)
        raise Stopped

    monkeypatch.setattr(Path, "replace", stop_after_the_first_move)
    with pytest.raises(Stopped):
        run(out, seed=1, overwrite=True)
    monkeypatch.setattr(Path, "replace", real_replace)
    assert sorted(staged) == OUTPUTS and staged != old
    # The staging folder was committed whole; the buffer, which readers look for, moves last and the old
    # one went first, so no buffer stands beside the other run's model.
    assert sorted(p.name for p in landing.iterdir()) == [f"{TASK}.npz", f"{TASK}_sac.zip"]
    assert not (out / f"{TASK}.npz").exists()
    assert (out / f"{TASK}_sac.json").read_bytes() == staged[f"{TASK}_sac.json"]
    assert (out / f"{TASK}_sac.zip").read_bytes() == old[f"{TASK}_sac.zip"]
    assert (out / f"{TASK}_checkpoints").is_dir()

    # The next call moves the rest, removes the finished run's checkpoints, then refuses to run it again.
    with pytest.raises(ExistingOutputError) as exc:
        run(out, seed=1, resume=True)
    assert str(exc.value) == f"{out / OUTPUTS[0]} already exists; pass --overwrite=true to replace it"
    assert contents(out) == staged and sorted(p.name for p in out.iterdir()) == OUTPUTS
    assert json.loads((out / f"{TASK}_sac.json").read_text())["seed"] == 1
    buffer = np.load(out / f"{TASK}.npz")
    assert buffer["dones"].shape == (STEPS,)


def test_finish_landing_moves_every_file_and_only_a_committed_folder(tmp_path):
    assert finish_landing(landing_dir(tmp_path / "t"), "t.npz") is False
    landing = landing_dir(tmp_path / "t")
    landing.mkdir()
    for name, text in [("t.npz", "new buffer"), ("t_sac.json", "new record")]:
        (landing / name).write_text(text)
    (tmp_path / "t.npz").write_text("old buffer")
    (tmp_path / "t_sac.zip").write_text("new model")  # moved before the stop
    assert finish_landing(landing, "t.npz") is True
    assert not landing.exists()
    assert {p.name: p.read_text() for p in tmp_path.iterdir()} == {
        "t.npz": "new buffer",
        "t_sac.json": "new record",
        "t_sac.zip": "new model",
    }
