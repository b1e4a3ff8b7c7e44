"""A SAC collection killed with SIGKILL resumes from its last checkpoint, and its buffer holds every
transition exactly once, in order; outputs and checkpoints are never replaced without a flag."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from lerobot_sodp.envs.metaworld_config import MetaworldStateEnvConfig
from lerobot_sodp.scripts import collect as collect_script

BIN = Path(sys.executable).parent
STEPS, EVERY, LEARNING_STARTS = 2000, 1000, 1500
ARGS = [
    "--behavior=sac",
    "--env.task=reach-v3",
    "--sac.backend=sb3",
    "--sac.train_freq=1",
    f"--sac.steps={STEPS}",
    f"--sac.checkpoint_every={EVERY}",
    f"--sac.learning_starts={LEARNING_STARTS}",
    "--sac.batch_size=32",
    "--sac.net_arch=[32,32]",
    "--progress=false",
]


def wait_for(path_glob, root: Path, proc: subprocess.Popen, timeout: float = 240.0) -> Path:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        found = sorted(root.glob(path_glob)) if root.is_dir() else []
        if found:
            return found[0]
        assert proc.poll() is None, proc.stderr.read()[-3000:]
        time.sleep(0.02)
    raise AssertionError(f"no {path_glob} in {root} after {timeout} s")


def test_sigkill_after_a_checkpoint_then_resume(tmp_path, monkeypatch):
    out = tmp_path / "sac"
    cmd = [str(BIN / "lerobot-sodp-collect"), *ARGS, f"--output_dir={out}"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        ckpt = wait_for("step_*", out / "reach-v3_checkpoints", proc)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    assert ckpt.name == f"step_{EVERY:09d}" and not (out / "reach-v3.npz").exists()
    saved = tmp_path / "first_checkpoint"
    shutil.copytree(ckpt, saved)
    with np.load(saved / "transitions.npz") as f:
        before = {k: f[k] for k in f.files}
    assert len(before["dones"]) == EVERY

    # An unfinished run is neither restarted nor continued without being asked.
    monkeypatch.setattr(sys, "argv", ["lerobot-sodp-collect", *ARGS, f"--output_dir={out}"])
    with pytest.raises(SystemExit) as exc:
        collect_script.main()
    assert "checkpoint of an unfinished run" in str(exc.value.code) and "--resume=true" in str(exc.value.code)

    # nor continued with other settings than it was made with
    resume = ["lerobot-sodp-collect", *ARGS, f"--output_dir={out}", "--resume=true"]
    monkeypatch.setattr(sys, "argv", [*resume, "--sac.batch_size=64"])
    with pytest.raises(SystemExit) as exc:
        collect_script.main()
    assert "the checkpoint was made with batch_size=32" in str(exc.value.code)

    monkeypatch.setattr(sys, "argv", resume)
    collect_script.main()
    buffer = dict(np.load(out / "reach-v3.npz"))
    assert len(buffer["dones"]) == STEPS and buffer["observations"].shape == (STEPS, 39)
    np.testing.assert_array_equal(np.flatnonzero(buffer["dones"]), np.arange(499, STEPS, 500))
    for key, value in before.items():  # the pre-kill prefix is the checkpoint's, transition for transition
        np.testing.assert_array_equal(buffer[key][:EVERY], value, err_msg=key)
    # after the checkpoint, the reset an uninterrupted run makes too: seeded by seed 0 + the step count
    env = MetaworldStateEnvConfig(task="reach-v3").make_single_env()
    env.reset(seed=EVERY)
    np.testing.assert_array_equal(buffer["observations"][EVERY], env.state_vector())
    record = json.loads((out / "reach-v3_sac.json").read_text())
    assert record["resumed_at"] == [EVERY] and record["env_steps"] == STEPS
    assert record["gradient_updates"] == STEPS - LEARNING_STARTS  # one per step after the warm-up, none twice
    assert not (out / "reach-v3_checkpoints").exists()  # a finished run leaves no checkpoint behind

    # A finished output is refused without --overwrite=true, and left as it was.
    stamp = (out / "reach-v3.npz").stat().st_mtime_ns
    with pytest.raises(SystemExit) as exc:
        collect_script.main()
    assert "already exists; pass --overwrite=true" in str(exc.value.code)
    assert (out / "reach-v3.npz").stat().st_mtime_ns == stamp
