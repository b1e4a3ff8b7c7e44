"""The paper-scale preset's SAC steps: 500k env steps per MT10 task with the checkpoint, resume and
learning-curve flags, kept resumable by the step runner; the older presets' SAC commands are unchanged."""

from __future__ import annotations

import sys
from pathlib import Path

from eval.reproduce_lib.presets import MT10, PAPER_SCALE_SAC_ARGS, PRESETS
from eval.reproduce_lib.steps import Step, run_steps, step_dir
from eval.reproduce_lib.tables import build_plan


def test_cpu_mt10_paper_plan():
    p = PRESETS["cpu-mt10-paper"]
    plan = build_plan(p, ("main",), Path("/nonexistent/work"))
    data_runs = [s for s in plan.find(kind="sac") if s.meta["steps"] == 500_000]
    assert sorted(s.meta["task"] for s in data_runs) == sorted(MT10)
    for s in data_runs:
        assert s.cmd[-len(PAPER_SCALE_SAC_ARGS) :] == list(PAPER_SCALE_SAC_ARGS) and s.resumable
        assert f"out/{s.meta['task']}_curve.json" in s.keep  # the ledger keeps the learning curve
    # the SAC row at the fine-tune budget: one 100k run per task, seed 0
    baselines = [s for s in plan.find(kind="sac") if s.meta["steps"] == 100_000]
    assert sorted(s.meta["task"] for s in baselines) == sorted(MT10) and {
        s.meta["seed"] for s in baselines
    } == {0}
    runs = plan.find(kind="finetune")
    assert len(runs) == 3 * 10 * 3 and {s.meta["seed"] for s in runs} == {0, 1, 2}
    pretrain_data = plan.steps[plan.planners["multi"].data_step].meta
    assert pretrain_data["select"] == "first:0.5" and sorted(pretrain_data["tasks"]) == sorted(MT10)
    # the presets that predate the flags keep their SAC commands (so their cached steps stay valid)
    old = build_plan(PRESETS["cpu-mt10"], ("main",), Path("/nonexistent/work")).find(kind="sac")[0]
    assert old.cmd[-1] == "--progress=false" and not old.resumable


def test_a_resumable_step_keeps_its_interrupted_folder(tmp_path):
    """The first run leaves a partial file and fails (as a killed SAC run leaves its checkpoint); the rerun of
    the same command finds it. A step that is not resumable starts from an empty folder."""
    work = tmp_path / "work"

    def step(name: str, resumable: bool) -> Step:
        part = step_dir(work, name) / "partial"
        code = (
            f"import pathlib, sys; p = pathlib.Path({str(part)!r}); "
            "sys.exit(0) if p.exists() else (p.write_text('x'), sys.exit(1))"
        )
        return Step(name, [sys.executable, "-c", code], resumable=resumable)

    for resumable, second in ((True, "done"), (False, "failed")):
        name = f"resumable_{resumable}"
        first = run_steps([step(name, resumable)], work, 1, poll_s=0.02, log=lambda _: None)
        assert first == {name: "failed"}
        assert run_steps([step(name, resumable)], work, 1, poll_s=0.02, log=lambda _: None) == {name: second}


def test_cpu_mt10_paper_dry_run(tmp_path, capsys):
    from eval import reproduce as rp

    assert (
        rp.main(["--preset=cpu-mt10-paper", "--tables=main", "--dry_run", f"--results_dir={tmp_path}"]) == 0
    )
    text = capsys.readouterr().out
    assert "--sac.steps=500000" in text and "--sac.checkpoint_every=25000 --resume=true" in text
    assert not (tmp_path / "cpu-mt10-paper").exists()
