"""lerobot-sodp-collect --behavior=sac: both backends, the update ratio, Meta-World's episode protocol and the
learning curve, each read back from what the collector wrote."""

from __future__ import annotations

import json
import os
import sys

import numpy as np
import pytest
from stable_baselines3.common.save_util import load_from_pkl

from eval.reproduce_lib.sac_eval import evaluate_sac
from lerobot_sodp.data.collection.sac import RunSchedule, segment_ends
from lerobot_sodp.data.collection.sac_backends import (
    XLA_ONE_THREAD,
    limit_to_one_cpu_thread,
    load_sac,
    model_backend,
    sac_class,
)
from lerobot_sodp.envs.metaworld_config import MetaworldStateEnvConfig
from lerobot_sodp.scripts import collect as collect_script

TINY = ["--sac.batch_size=32", "--sac.net_arch=[32,32]", "--progress=false"]


def collect(monkeypatch, *args: str) -> None:
    monkeypatch.setattr(sys, "argv", ["lerobot-sodp-collect", "--behavior=sac", *TINY, *args])
    collect_script.main()


@pytest.mark.parametrize(
    ("backend", "train_freq", "gradient_steps", "model_module"),
    [("sbx", 4, 2, "sbx"), ("sb3", 1, 1, "stable_baselines3")],
)
def test_backend_and_update_ratio_reach_the_model(
    tmp_path, monkeypatch, backend, train_freq, gradient_steps, model_module
):
    out = tmp_path / "sac"
    collect(
        monkeypatch,
        "--env.task=reach-v3",
        "--sac.steps=1000",
        "--sac.learning_starts=200",
        f"--sac.backend={backend}",
        f"--sac.train_freq={train_freq}",
        f"--sac.gradient_steps={gradient_steps}",
        "--sac.eval_every=500",
        "--sac.eval_episodes=2",
        f"--output_dir={out}",
    )
    model_path = out / "reach-v3_sac.zip"
    assert model_backend(model_path) == backend
    model = load_sac(model_path)
    assert type(model).__module__.split(".")[0] == model_module
    # one phase of `gradient_steps` updates after every `train_freq` env steps past learning_starts
    expected_updates = (1000 - 200) // train_freq * gradient_steps
    assert model._n_updates == expected_updates and model.num_timesteps == 1000
    record = json.loads((out / "reach-v3_sac.json").read_text())
    assert record["gradient_updates"] == expected_updates
    assert record["settings"]["backend"] == backend and record["settings"]["train_freq"] == train_freq
    buffer = dict(np.load(out / "reach-v3.npz"))
    assert buffer["observations"].shape == (1000, 39) and buffer["success"].shape == (1000,)
    # the learning curve: a deterministic evaluation every 500 env steps, 2 episodes each
    curve = json.loads((out / "reach-v3_curve.json").read_text())
    assert [p["env_steps"] for p in curve["points"]] == [500, 1000]
    assert all(p["episodes"] == 2 and 0.0 <= p["success_rate"] <= 1.0 for p in curve["points"])
    assert curve["deterministic"] and curve["first_seed"] == 100_000
    # the SAC row's evaluator loads either backend's model and scores it as the last curve point did
    scored = evaluate_sac(model_path, "reach-v3", n_episodes=2, seed=100_000)["per_group"]["reach-v3"]
    assert scored["avg_sum_reward"] == pytest.approx(curve["points"][-1]["avg_return"], rel=1e-6)


def test_sac_episodes_last_500_steps_through_an_early_success(tmp_path, monkeypatch):
    """handle-press with seed 1: SAC's uniform warm-up actions press the handle at step 120 of the first
    episode. The data learner's episode goes on to the time limit, and SAC's buffer holds it as a truncation
    (bootstrapped); --sac.terminate_on_success=true ends it at the success instead."""
    args = [
        "--env.task=handle-press-v3",
        "--seed=1",
        "--sac.backend=sb3",
        "--sac.steps=1000",
        "--sac.learning_starts=1000",
        "--sac.save_sb3_buffer=true",
    ]
    collect(monkeypatch, *args, f"--output_dir={tmp_path / 'full'}")
    buffer = dict(np.load(tmp_path / "full" / "handle-press-v3.npz"))
    first_success = int(np.flatnonzero(buffer["success"])[0])
    assert first_success < 499, "the precondition: a success before the time limit"
    np.testing.assert_array_equal(np.flatnonzero(buffer["dones"]), [499, 999])
    sb3 = load_from_pkl(tmp_path / "full" / "handle-press-v3_replay_buffer.pkl")
    np.testing.assert_array_equal(sb3.timeouts[:, 0], buffer["dones"])  # every episode end is a truncation
    assert not (sb3.dones[:, 0] * (1 - sb3.timeouts[:, 0])).any()  # no terminal transition

    collect(monkeypatch, *args, "--sac.terminate_on_success=true", f"--output_dir={tmp_path / 'stop'}")
    stopped = dict(np.load(tmp_path / "stop" / "handle-press-v3.npz"))
    np.testing.assert_array_equal(
        stopped["observations"][: first_success + 1], buffer["observations"][: first_success + 1]
    )
    assert int(np.flatnonzero(stopped["dones"])[0]) == first_success


def test_segment_ends_pause_at_every_checkpoint_and_curve_point():
    assert segment_ends(2000, RunSchedule(checkpoint_every=1000, eval_every=500)) == [500, 1000, 1500, 2000]
    assert segment_ends(2000, RunSchedule(checkpoint_every=1000), start=1000) == [2000]
    assert segment_ends(1200, RunSchedule()) == [1200]


def test_bad_sac_options_are_refused(monkeypatch, tmp_path):
    for bad, message in [
        ("--sac.backend=tf", "--sac.backend must be one of"),
        ("--sac.train_freq=0", "--sac.train_freq must be >= 1"),
        ("--sac.checkpoint_every=-1", "--sac.checkpoint_every must be >= 0"),
    ]:
        with pytest.raises(SystemExit) as exc:
            collect(monkeypatch, bad, f"--output_dir={tmp_path}")
        assert message in str(exc.value.code), (bad, exc.value.code)


def test_a_checkpoint_inside_an_episode_ends_it_as_a_truncation(tmp_path, monkeypatch):
    """A checkpoint that falls inside an episode closes it (bootstrapped) so that a resumed run, which starts
    a fresh episode, writes the same kind of buffer as an uninterrupted one. Budgets that are not multiples
    of train_freq run exactly: 301 env steps between checkpoints, 602 in all."""
    collect(
        monkeypatch,
        "--env.task=reach-v3",
        "--sac.backend=sb3",
        "--sac.train_freq=4",
        "--sac.steps=602",
        "--sac.learning_starts=600",
        "--sac.checkpoint_every=301",
        "--sac.save_sb3_buffer=true",
        f"--output_dir={tmp_path}",
    )
    buffer = dict(np.load(tmp_path / "reach-v3.npz"))
    assert len(buffer["dones"]) == 602
    np.testing.assert_array_equal(np.flatnonzero(buffer["dones"]), [300])
    sb3 = load_from_pkl(tmp_path / "reach-v3_replay_buffer.pkl")
    np.testing.assert_array_equal(sb3.timeouts[:, 0], buffer["dones"])
    # the episode after the cut starts from a reset seeded by the step count (seed 0 + 301 env steps)
    env = MetaworldStateEnvConfig(task="reach-v3").make_single_env()
    env.reset(seed=301)
    np.testing.assert_array_equal(buffer["observations"][301], env.state_vector())
    assert not np.array_equal(buffer["observations"][301], sb3.next_observations[300, 0])
    # past learning_starts: one phase at 601 (4 steps from 597) and one at 602 (the 1-step remainder)
    assert json.loads((tmp_path / "reach-v3_sac.json").read_text())["gradient_updates"] == 2


def test_only_the_scripts_pin_the_process_to_one_thread(monkeypatch, tmp_path):
    """Loading a backend leaves torch's thread count and XLA's flags as they were; the collector's console
    script sets them, before training, for the backend it trains with."""
    import torch

    for name in ("XLA_FLAGS", "JAX_PLATFORMS"):
        monkeypatch.delenv(name, raising=False)
    torch.set_num_threads(2)  # the conftest fixture gives the count back
    assert sac_class("sb3").__module__.startswith("stable_baselines3")
    assert sac_class("sbx").__module__.startswith("sbx")
    assert torch.get_num_threads() == 2 and "XLA_FLAGS" not in os.environ
    with pytest.raises(ValueError, match="Unknown SAC backend 'tf'"):
        limit_to_one_cpu_thread("tf")
    limit_to_one_cpu_thread("sbx")
    assert os.environ["XLA_FLAGS"] == XLA_ONE_THREAD and os.environ["JAX_PLATFORMS"] == "cpu"
    assert torch.get_num_threads() == 2  # sbx trains without torch

    collect(monkeypatch, "--env.task=reach-v3", "--sac.backend=sb3", "--sac.steps=50",
            "--sac.learning_starts=50", f"--output_dir={tmp_path}")  # fmt: skip
    assert torch.get_num_threads() == 1
