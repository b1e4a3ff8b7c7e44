"""The paper presets' pre-training step checkpoints every `pretrain_save_every` steps and, stopped (a
session's end stops it), continues from its last checkpoint when the runner starts again; the presets before
it keep their commands, so their cached steps."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import sys
from pathlib import Path

from helpers import make_state_dataset
from safetensors.torch import load_file

from eval.reproduce_lib.plan import Plan
from eval.reproduce_lib.presets import PRESETS
from eval.reproduce_lib.steps import DONE, Step, run_steps, step_dir
from eval.reproduce_lib.tables import build_plan


def _pretrain_step(preset_name: str) -> Step:
    plan = build_plan(PRESETS[preset_name], ("main",), Path("/nonexistent/work"))
    return plan.steps[plan.planners["multi"].step]


def test_paper_presets_checkpoint_their_pretraining_and_the_older_presets_keep_their_commands():
    for name in ("cpu-mt10-paper", "cpu-mt10-paper-pilot"):
        step = _pretrain_step(name)
        assert "--steps=100000" in step.cmd and "--save_freq=10000" in step.cmd
        assert step.resumable and step.continue_cmd is not None
    for name in ("cpu-small", "cpu-mt10"):
        step = _pretrain_step(name)
        assert f"--save_freq={PRESETS[name].pretrain_steps}" in step.cmd
        assert not step.resumable and step.continue_cmd is None


def test_continue_cmd_needs_a_saved_checkpoint(tmp_path):
    plan = Plan(PRESETS["cpu-mt10-paper-pilot"], ("main",), tmp_path)
    folder = tmp_path / "steps" / "pretrain_x"
    assert plan.continue_training(folder) is None
    config = folder / "out/checkpoints/last/pretrained_model/train_config.json"
    config.parent.mkdir(parents=True)
    config.write_text("{}")
    cmd = plan.continue_training(folder)
    assert Path(cmd[0]).name == "lerobot-sodp-train"
    assert cmd[1:] == ["--resume=true", f"--config_path={config}", f"--output_dir={folder / 'out'}"]


def test_a_stopped_pretraining_step_continues_from_its_last_checkpoint(tmp_path):
    """A real 20-step lerobot-sodp-train step through the runner, checkpoints at 10 and 20; its folder is then
    put back as a run stopped after step 10 (no step-20 checkpoint, no done record). Started again, the
    runner resumes it: the step-10 checkpoint is the one the run went on from, and it ends at step 20."""
    root = make_state_dataset(tmp_path / "ds", n_episodes=3, length=30, repo_id="local/resume")
    preset = dataclasses.replace(
        PRESETS["cpu-mt10-paper-pilot"],
        pretrain_steps=20,
        pretrain_save_every=10,
        batch_size=8,
        num_workers=0,
    )
    work = tmp_path / "work"
    plan = Plan(preset, ("main",), work)
    plan.add(Step("data_resume", [sys.executable, "-c", ""]))
    planner = plan.pretrain("multi", ("data_resume", root, "local/resume"), ("reach-v3",), "all", 20,
                            preset.config_path, "metaworld_state")  # fmt: skip
    steps = list(plan.steps.values())
    logs: list[str] = []
    assert run_steps(steps, work, 1, poll_s=0.05, log=logs.append)[planner.step] == "done"
    checkpoints = step_dir(work, planner.step) / "out" / "checkpoints"
    assert sorted(p.name for p in checkpoints.iterdir()) == ["000010", "000020", "last"]
    step10 = load_file(checkpoints / "000010" / "pretrained_model" / "model.safetensors")

    # the folder as a run stopped between its two checkpoints leaves it
    (step_dir(work, planner.step) / DONE).unlink()
    for path in sorted((checkpoints / "000020").rglob("*"), reverse=True):
        path.unlink() if path.is_file() else path.rmdir()
    (checkpoints / "000020").rmdir()
    (checkpoints / "last").unlink()
    os.symlink("000010", checkpoints / "last")

    logs.clear()
    assert run_steps(steps, work, 1, poll_s=0.05, log=logs.append)[planner.step] == "done"
    assert any(line.startswith(f"[resume] {planner.step}") for line in logs), logs
    log = (step_dir(work, planner.step) / "log.txt").read_text()
    assert (
        "--resume=true" not in (step_dir(work, planner.step) / "cmd.txt").read_text()
    )  # the step's identity
    state = checkpoints / "000020" / "training_state" / "training_step.json"
    assert json.loads(state.read_text())["step"] == 20
    logged = [int(n) for n in re.findall(r"\bstep:(\d+) ", log)]
    assert logged and min(logged) > 10 and max(logged) == 20, logged  # steps 1-10 were not trained again
    resumed_from = load_file(checkpoints / "000010" / "pretrained_model" / "model.safetensors")
    assert all((step10[k] == resumed_from[k]).all() for k in step10)
