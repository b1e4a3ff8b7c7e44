"""The paper-scale preset's SAC steps: 500k env steps per MT10 task with the checkpoint, resume and
learning-curve flags, kept resumable by the step runner; the older presets' SAC commands are unchanged."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
from helpers import fabricate_step_outputs

from eval.reproduce_lib.presets import MT10, PAPER_SCALE_SAC_ARGS, PRESETS
from eval.reproduce_lib.render import sac_label
from eval.reproduce_lib.report import write_report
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
    # SAC's rows come from the data runs (scored at 500k, and their curve at 100k): no SAC run of its own
    assert {s.meta["steps"] for s in plan.find(kind="sac")} == {500_000}
    scored = {s.meta["model"] for s in plan.find(kind="eval") if s.meta["model"].startswith("sac_")}
    assert scored == {s.name for s in data_runs}
    runs = plan.find(kind="finetune")
    assert len(runs) == 3 * 10 * 3 and {s.meta["seed"] for s in runs} == {0, 1, 2}
    pretrain_data = plan.steps[plan.planners["multi"].data_step]
    assert pretrain_data.meta["select"] == "first:0.5" and sorted(pretrain_data.meta["tasks"]) == sorted(MT10)
    # its 10 x 250k frames stay out of the ledger (and the repository); the planner does not
    assert pretrain_data.keep == () and plan.steps[plan.planners["multi"].step].keep
    small = build_plan(PRESETS["cpu-mt10"], ("main",), Path("/nonexistent/work"))
    assert small.steps[small.planners["multi"].data_step].keep == ("out",)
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


def test_a_continued_step_is_timed_over_all_its_invocations(tmp_path):
    """A resumable step that fails after 0.6 s and then finishes in 0.2 s in a rerun records both runs' wall
    time and the two invocations; a step done in one run names no invocation count."""
    work = tmp_path / "work"
    part = step_dir(work, "timed") / "partial"
    code = (
        f"import pathlib, sys, time; p = pathlib.Path({str(part)!r}); done = p.exists(); "
        "time.sleep(0.2 if done else 0.6); p.write_text('x'); sys.exit(0 if done else 1)"
    )
    timed = Step("timed", [sys.executable, "-c", code], resumable=True)
    assert run_steps([timed], work, 1, poll_s=0.02, log=lambda _: None) == {"timed": "failed"}
    elapsed = json.loads((step_dir(work, "timed") / "elapsed.json").read_text())
    assert elapsed["invocations"] == 1 and elapsed["wall_s"] >= 0.6, elapsed
    assert run_steps([timed], work, 1, poll_s=0.02, log=lambda _: None) == {"timed": "done"}
    done = json.loads((step_dir(work, "timed") / "done.json").read_text())
    assert done["invocations"] == 2 and done["wall_s"] >= 0.8, done

    once = Step("once", [sys.executable, "-c", "import time; time.sleep(0.2)"], resumable=True)
    assert run_steps([once], work, 1, poll_s=0.02, log=lambda _: None) == {"once": "done"}
    done = json.loads((step_dir(work, "once") / "done.json").read_text())
    assert "invocations" not in done and done["wall_s"] >= 0.2, done


def test_cpu_mt10_paper_dry_run(tmp_path, capsys):
    from eval import reproduce as rp

    assert (
        rp.main(["--preset=cpu-mt10-paper", "--tables=main", "--dry_run", f"--results_dir={tmp_path}"]) == 0
    )
    text = capsys.readouterr().out
    assert "--sac.steps=500000" in text and "--sac.checkpoint_every=25000 --resume=true" in text
    assert not (tmp_path / "cpu-mt10-paper").exists()


def test_paper_preset_report_has_the_curve_row_the_goals_and_the_papers_numbers(tmp_path):
    """At small budgets: SAC's row at the fine-tune budget is each data run's curve point there (no run of
    its own), every goal is judged against the numbers it names, and the paper's rows stand beside ours."""
    tasks = ("reach-v3", "push-v3", "drawer-close-v3")
    p = dataclasses.replace(
        PRESETS["cpu-mt10-paper"], pretrain_tasks=tasks, finetune_tasks=tasks, sac_steps=4000,
        sac_baseline_steps=4000, sac_curve_rows=(2000,), seeds=(0,), forgetting_tasks=(),
        goals=(("first_half_successes", 2), ("bc_mean", 101.0), ("sac_at_2000_mean", 0.0)),
    )  # fmt: skip
    plan = build_plan(p, ("main",), tmp_path / "work")
    assert {s.meta["steps"] for s in plan.find(kind="sac")} == {4000}
    written = fabricate_step_outputs(plan, np.random.default_rng(1))
    status = run_steps(list(plan.steps.values()), plan.work, 2, log=lambda _: None)
    losses = [0.5, 0.4, 0.35, 0.33, 0.32, 0.31, 0.305, 0.30, 0.30, 0.299]
    log = "".join(f"INFO step:{k}K smpl:{k * 64}K loss:{x} grdn:0.5\n" for k, x in enumerate(losses, 1))
    (step_dir(plan.work, plan.planners["multi"].step) / "log.txt").write_text(log)
    results = json.loads((write_report(plan, tmp_path, status, 1.0).parent / "results.json").read_text())
    text = (tmp_path / "report.md").read_text()
    curve = {}
    for t in tasks:
        points = json.loads((plan.out(f"sac_{t}_n4000_seed0") / f"{t}_curve.json").read_text())["points"]
        curve[t] = 100 * next(pt["success_rate"] for pt in points if pt["env_steps"] == 2000)
    assert results["main"]["sac_at_2000"] == {t: [curve[t]] for t in tasks}
    row = "| SAC from scratch, 2,000 env steps (the data runs' learning curve, 20 episodes) | "
    mean_curve = np.mean(list(curve.values()))
    assert row + " | ".join(f"{curve[t]:.1f}" for t in tasks) + f" | {mean_curve:.1f} |" in text
    sac = {t: written[f"eval_sac_{t}_n4000_seed0"][t]["pc_success"] for t in tasks}
    assert results["main"]["sac"] == {t: [sac[t]] for t in tasks}
    # goals: counted from the data table, the means from the main table; a miss says by how much
    holding = sum(results["data"][t]["first:0.5"]["success_share"] > 0 for t in tasks)
    verdict = "met" if holding >= 2 else f"missed by {2 - holding:.1f}"
    assert f"| tasks whose pre-training half holds a success (of 3) | >= 2 | {holding} | {verdict} |" in text
    bc = np.mean([results["main"]["bc"][t][0] for t in tasks])
    assert f"| >= 101 | {bc:.1f} | missed by {101 - bc:.1f} |" in text
    assert f"| >= 0 | {mean_curve:.1f} | met |" in text
    # the paper's numbers: per task where its MT10 set has the task (push, reach, drawer-close all do)
    paper_row = "| the paper: SODP, sub-optimal pre-training | 68.7 | 33.3 | 100.0 | 65.27 (its 10 tasks) |"
    assert paper_row in text
    assert "(the paper: 65.27 vs single-task SAC 60.01 on its MT10 set.)" in text
    # the data line names the SAC the preset's flags run; presets without them ran the earlier collector's
    assert "- Data: SAC (sbx, 1 update(s) per 2 env steps) for 4,000 env steps per task" in text
    assert sac_label(()) == "stable-baselines3"
    # the planner's loss curve and whether it flattened: (0.30 + 0.299) / (0.305 + 0.30) - 1 = -1.0%
    assert "Multi-task pre-training loss: 0.500 at 1,000, 0.400 at 2,000," in text
    assert "the fifth before: -1.0%, flattened (flattened: within 3%" in text


def test_the_pilot_is_the_paper_preset_on_three_tasks_and_one_seed():
    """The pilot's SAC commands are the 10-task preset's for its tasks (so its curves are that preset's
    data runs), its planner pre-trains on those 3 tasks only, and each core arm runs once per task."""
    pilot = build_plan(PRESETS["cpu-mt10-paper-pilot"], ("main",), Path("/nonexistent/work"))
    full = build_plan(PRESETS["cpu-mt10-paper"], ("main",), Path("/nonexistent/work"))
    tasks = ("push-v3", "window-open-v3", "reach-v3")
    assert [s.meta["task"] for s in pilot.find(kind="sac")] == list(tasks)  # the order they run in
    for s in pilot.find(kind="sac"):
        assert s.cmd == full.steps[s.name].cmd and s.meta["steps"] == 500_000
    assert sorted(pilot.steps[pilot.planners["multi"].data_step].meta["tasks"]) == sorted(tasks)
    runs = pilot.find(kind="finetune")
    assert sorted((s.meta["task"], s.meta["variant"]) for s in runs) == sorted(
        (t, v) for t in tasks for v in ("bc", "none", "bc_only")
    )
    assert {s.meta["seed"] for s in runs} == {0}
    assert "--finetune.total_env_steps=99500" in runs[0].cmd  # 25 iterations of 8 envs x 500: 100k env steps
