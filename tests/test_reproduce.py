"""`python -m eval.reproduce`: every preset's plan (dry run), the step cache, and the paper-ordering verdicts.

No CPU work: the dry runs only print commands, and the cache tests run tiny `python -c` steps.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest
from helpers import fabricate_step_outputs

from eval import reproduce as rp
from eval.reproduce_lib.presets import PRESETS, VARIANTS
from eval.reproduce_lib.report import write_report
from eval.reproduce_lib.results import read_results
from eval.reproduce_lib.steps import Step, run_steps, step_dir
from eval.reproduce_lib.tables import TABLES, build_plan
from eval.reproduce_lib.tables.multitask import heldout_tasks
from eval.reproduce_lib.verdicts import FAILS, HOLDS, WITHIN_NOISE, compare, ordering_verdicts

REPO_ROOT = Path(__file__).resolve().parents[1]

ALL_TABLES = "main,transfer,forgetting,quality,lambda,adroit,multitask"


@pytest.mark.parametrize("preset", ["smoke", "cpu-small", "gpu"])
def test_dry_run_prints_every_command_and_writes_nothing(preset, tmp_path, capsys):
    out = tmp_path / "results"
    assert rp.main([f"--preset={preset}", f"--tables={ALL_TABLES}", "--dry_run", f"--results_dir={out}"]) == 0
    text = capsys.readouterr().out
    assert not out.exists()  # a dry run creates nothing
    p = PRESETS[preset]
    plan = build_plan(p, tuple(TABLES), out / "work")
    assert f"{len(plan.steps)} of {len(plan.steps)} steps would run (0 cached)" in text
    for step in plan.steps.values():
        assert f"] {step.name} (cores" in text
    # every CLI of the pipeline appears with its key flags
    assert "lerobot-sodp-collect --behavior=sac" in text
    assert "--format=flat" in text and "--select=first:0.5" in text and "--select=last:0.5" in text
    assert f"--config_path={REPO_ROOT / p.config_path}" in text
    assert f"--finetune.total_env_steps={p.ft_total_env_steps_flag}" in text
    assert "--eval.use_async_envs=false" in text and "--env.render_size=64" in text
    for variant in p.variants:
        (reg, objective) = VARIANTS[variant]
        assert any(
            f"--finetune.reg={reg}" in s.cmd
            and (objective == "ppo" or f"--finetune.objective={objective}" in s.cmd)
            for s in plan.find(kind="finetune", variant=variant)
        )
    ft = plan.find(kind="finetune", planner="multi", variant="pretrain")
    for s in ft:
        assert any(a.startswith("--finetune.pretrain_dataset.root=") for a in s.cmd)
        assert "--finetune.pretrain_dataset.repo_id=local/multi_first0.5" in s.cmd
    # lambda = 1 is the main table's bc run, not a second one
    assert not any("bc_lam1_" in name for name in plan.steps)
    # Adroit: point-cloud SAC -> DP3 zarr first 30% -> the point-cloud config -> fine-tune and eval on adroit
    for task in p.adroit_tasks:
        assert f"--env.type=adroit --env.task={task}" in text
        assert f"--format=dp3_zarr --input={out / 'work' / 'steps'}" in text
        (run,) = plan.find(kind="finetune", planner=f"adroit-{task}", seed=p.seeds[0])
        assert "--env.type=adroit" in run.cmd
        assert f"--finetune.total_env_steps={p.adroit_ft_env_steps}" in run.cmd
    assert "--select=first:0.3" in text and "policies/sodp_adroit_pointcloud.json" in text


def test_cpu_small_main_plan_counts(tmp_path):
    p = PRESETS["cpu-small"]
    plan = build_plan(p, ("main",), tmp_path / "work")
    kinds = {k: len(plan.find(kind=k)) for k in ("sac", "data", "pretrain", "finetune", "eval")}
    # SAC: the 4 data runs and the 3 from-scratch baselines at the fine-tune budget (seed 0)
    assert p.ft_env_steps == 100_000 and p.sac_steps == 24_000
    # fine-tunes: SODP, PPO only and BC-only on 3 seeds, kl and pretrain on 2, x 3 tasks, from the multi-task
    # planner; SODP from each single-task planner on 2 seeds
    # evaluations: the multi-task planner at its own DDIM steps and at the fine-tune's, 3 single-task
    # planners, 45 fine-tunes, 3 SAC baselines
    assert kinds == {"sac": 7, "data": 5, "pretrain": 4, "finetune": 27 + 12 + 6, "eval": 2 + 3 + 45 + 3}
    multi = plan.planners["multi"].step
    (short,) = [s for s in plan.find(kind="eval", model=multi) if s.meta["ddim_steps"]]
    assert short.meta["ddim_steps"] == p.ft_ddim_steps == 5 and "--policy.num_inference_steps=5" in short.cmd
    assert all("--finetune.ddim_steps=5" in s.cmd for s in plan.find(kind="finetune"))
    assert {s.meta["seed"] for s in plan.find(kind="finetune", variant="bc_only")} == {0, 1, 2}
    assert {s.meta["seed"] for s in plan.find(kind="finetune", variant="kl")} == {0, 1}
    # the core comparison runs first: every seed of bc, none and bc_only before any kl or pretrain run
    order = [s.meta["variant"] for s in plan.steps.values() if s.meta["kind"] == "finetune"]
    assert set(order[:27]) == {"bc", "none", "bc_only"}
    single = plan.planners["single-reach-v3"]
    assert plan.steps["ft_reach-v3_single-reach-v3_bc_seed1"].deps == (single.step,)
    # its cached planners came from lerobot-train; the other presets pre-train through the fast data path
    assert Path(plan.steps[plan.planners["multi"].step].cmd[0]).name == "lerobot-train"
    smoke = build_plan(PRESETS["smoke"], ("main",), tmp_path / "smoke")
    assert Path(smoke.steps[smoke.planners["multi"].step].cmd[0]).name == "lerobot-sodp-train"
    # the budget flag gives exactly ft_iterations iterations of n_envs x 500 steps
    assert p.ft_total_env_steps_flag == 99_500
    assert 24 * 4000 < p.ft_total_env_steps_flag <= 25 * 3990
    # every dependency is a step of the plan, and pre-training waits for its data
    for s in plan.steps.values():
        assert all(d in plan.steps for d in s.deps)
    multi = plan.planners["multi"]
    assert plan.steps[multi.step].deps == (multi.data_step,)
    assert set(plan.steps[multi.data_step].deps) == {f"sac_{t}_n24000_seed0" for t in p.pretrain_tasks}
    assert plan.steps[multi.step].slots == 2


def test_cpu_multitask_plan_one_run_over_four_tasks_beside_per_task_copies(tmp_path):
    p = PRESETS["cpu-multitask"]
    assert (
        rp.main(["--preset=cpu-multitask", "--tables=multitask", "--dry_run", f"--results_dir={tmp_path}"])
        == 0
    )
    with pytest.raises(ValueError, match="pre-trains none"):
        build_plan(p, ("main", "transfer"), tmp_path / "work")
    plan = build_plan(p, ("main", "multitask"), tmp_path / "work")
    assert set(plan.planners) == {"multi"}  # no single-task planners in this preset
    copies = plan.find(kind="finetune")
    assert sorted((s.meta["task"], s.meta["seed"]) for s in copies) == sorted(
        (t, seed) for t in p.finetune_tasks for seed in (0, 1)
    )
    runs = plan.find(kind="finetune_multi")
    assert [s.meta["seed"] for s in runs] == [0, 1]
    n = len(p.finetune_tasks)
    for s in runs:
        assert f"--env.task={','.join(p.finetune_tasks)}" in s.cmd and "--finetune.reg=bc" in s.cmd
        # the same total budget as the n copies together: n x ft_iterations iterations of n_envs envs
        (flag,) = [a for a in s.cmd if a.startswith("--finetune.total_env_steps=")]
        budget = int(flag.split("=")[1])
        assert (n * p.ft_iterations - 1) * p.n_envs * 500 < budget <= n * p.ft_iterations * p.n_envs * 500
        assert budget == n * p.ft_env_steps - p.n_envs * 500 // 8
    held = ("button-press-topdown-v3", "drawer-open-v3")
    assert heldout_tasks(p) == held
    # the one planner is scored on the fine-tune tasks and the held-out ones, each copy on the held-out too
    for s in runs:
        assert {e.meta["tasks"] for e in plan.find(kind="eval", model=s.name)} == {p.finetune_tasks, held}
    for s in copies:
        assert {e.meta["tasks"] for e in plan.find(kind="eval", model=s.name)} == {(s.meta["task"],), held}
    with pytest.raises(ValueError, match="single_task_finetune needs single_task_planners"):
        type(p)(single_task_finetune=True)


def test_multitask_report_from_finished_steps(tmp_path):
    import numpy as np

    p = PRESETS["cpu-multitask"]
    plan = build_plan(p, ("main", "multitask"), tmp_path / "work")
    written = fabricate_step_outputs(plan, np.random.default_rng(3))
    status = run_steps(list(plan.steps.values()), plan.work, 2, log=lambda _: None)
    text = write_report(plan, tmp_path, status, elapsed_s=5.0).read_text()
    assert "## One planner fine-tuned on several tasks at once vs per-task copies" in text
    tasks, held = list(p.finetune_tasks), ["button-press-topdown-v3", "drawer-open-v3"]
    runs = [s.name for s in plan.find(kind="finetune_multi")]
    one = {t: [written[f"eval_{r}__ft"][t]["pc_success"] for r in runs] for t in tasks}
    copies = {
        t: [written[f"eval_ft_{t}_multi_bc_seed{k}__{t}"][t]["pc_success"] for k in (0, 1)] for t in tasks
    }
    fmt = lambda v: f"{np.mean(v):.1f} ± {np.std(v, ddof=1):.1f}"  # noqa: E731
    one_row = " | ".join(fmt(one[t]) for t in tasks)
    assert f"(`--env.task={','.join(tasks)}`, 208,000 env steps) | {one_row} |" in text
    copies_row = " | ".join(fmt(copies[t]) for t in tasks)
    assert f"| 4 per-task copies (`reg=bc`, 52,000 env steps each) | {copies_row} |" in text
    diff = np.mean([np.mean(one[t]) - np.mean(copies[t]) for t in tasks])
    assert f"({diff:+.1f} points on the mean over 4 task(s);" in text
    held_one = [np.mean([written[f"eval_{r}__heldout"][t]["pc_success"] for t in held]) for r in runs]
    assert f"| one multi-task planner (mean over seeds) | {fmt(held_one)} |" in text
    assert "**one multi-task planner > per-task copies: " in text
    assert "2,000 env steps per multi-task run, 500 per copy (2,000 for 4 copies)" in text
    assert (tmp_path / "learning_curve_multitask.png").stat().st_size > 1000
    assert (tmp_path / "metrics" / f"{runs[0]}.csv").exists()
    curves = read_results(tmp_path)["extra"]["multitask"]["curves"]
    # the one run's curve is per task, against env steps per task (its total / 4)
    assert curves["reach-v3"][0] == [[1000.0, 25.0], [2000.0, 50.0], [3000.0, 75.0]]


def test_presets_validate_and_match_the_project():
    from lerobot_sodp.envs.metaworld_config import MT10_TASKS

    assert PRESETS["gpu"].pretrain_tasks == MT10_TASKS
    base = PRESETS["smoke"]
    with pytest.raises(ValueError, match="not in pretrain_tasks"):
        type(base)(finetune_tasks=("push-v3",))
    with pytest.raises(ValueError, match="unknown variants"):
        type(base)(variants=("bc", "ppo"))
    with pytest.raises(ValueError, match="not unseen"):
        type(base)(transfer_tasks=("reach-v3",))
    with pytest.raises(SystemExit, match="unknown"):
        rp.main(["--preset=smoke", "--tables=main,bogus", "--dry_run"])


def _py(code: str) -> list[str]:
    return [sys.executable, "-c", code]


def test_cache_skips_finished_steps_and_redoes_partial_ones(tmp_path):
    work = tmp_path / "work"
    counter = tmp_path / "runs.txt"
    count = f"open({str(counter)!r}, 'a').write('{{}}\\n')"
    out_a = step_dir(work, "a") / "out.txt"
    steps = [
        Step("a", _py(f"{count.format('a')}; open({str(out_a)!r}, 'w').write('42')")),
        Step("b", _py(f"{count.format('b')}; assert open({str(out_a)!r}).read() == '42'"), deps=("a",)),
        Step("c", _py(f"{count.format('c')}; raise SystemExit(3)")),
        Step("d", _py(count.format("d")), deps=("c", "a")),
    ]
    logs: list[str] = []
    status = run_steps(steps, work, slots=2, log=logs.append, poll_s=0.05)
    assert status == {"a": "done", "b": "done", "c": "failed", "d": "skipped"}
    assert sorted(counter.read_text().split()) == ["a", "b", "c"]
    done = json.loads((step_dir(work, "a") / "done.json").read_text())
    assert done["name"] == "a" and done["wall_s"] >= 0 and done["cmd"] == steps[0].cmd
    assert not (step_dir(work, "c") / "done.json").exists()
    assert any("[FAILED] c (exit 3)" in line for line in logs)

    # rerun: finished steps are skipped, the failed one is retried (and fails again)
    status = run_steps(steps, work, slots=2, log=logs.append, poll_s=0.05)
    assert status == {"a": "cached", "b": "cached", "c": "failed", "d": "skipped"}
    assert sorted(counter.read_text().split()) == ["a", "b", "c", "c"]

    # a folder without done.json is a crashed attempt: removed, then the step runs again
    (step_dir(work, "b") / "done.json").unlink()
    junk = step_dir(work, "b") / "partial.bin"
    junk.write_text("half written")
    status = run_steps(steps[:2], work, slots=1, log=logs.append, poll_s=0.05)
    assert status == {"a": "cached", "b": "done"}
    assert not junk.exists()
    assert sorted(counter.read_text().split()) == ["a", "b", "b", "c", "c"]

    # a changed command makes a step stale, and whatever depends on it runs again too
    steps[0].cmd = steps[0].cmd[:-1] + [steps[0].cmd[-1] + "  # edited"]
    status = run_steps(steps[:2], work, slots=2, log=logs.append, poll_s=0.05)
    assert status == {"a": "done", "b": "done"}
    assert any(line.startswith("[stale] a") for line in logs)
    assert sorted(counter.read_text().split()) == ["a", "a", "b", "b", "b", "c", "c"]

    # a dry run reports the cache state and runs nothing
    status = run_steps(steps, work, slots=2, dry_run=True, log=logs.append)
    assert status == {"a": "cached", "b": "cached", "c": "dry_run", "d": "dry_run"}
    assert sorted(counter.read_text().split()) == ["a", "a", "b", "b", "b", "c", "c"]


def test_sigterm_stops_the_running_steps_instead_of_orphaning_them(tmp_path):
    """The orchestrator in its own process gets SIGTERM while a step sleeps: the step's process ends too,
    and no done.json is written."""
    import signal
    import subprocess
    import time

    pid_file = tmp_path / "child.pid"
    sleeper = f"import os, time; open({str(pid_file)!r}, 'w').write(str(os.getpid())); time.sleep(120)"
    driver = (
        "from eval.reproduce_lib.steps import Step, run_steps; "
        f"run_steps([Step('s', {_py(sleeper)!r})], {str(tmp_path / 'work')!r}, 1, log=print, poll_s=0.05)"
    )
    orchestrator = subprocess.Popen(
        _py(driver), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO_ROOT
    )
    deadline = time.monotonic() + 60
    while not pid_file.exists() or not pid_file.read_text():
        assert time.monotonic() < deadline and orchestrator.poll() is None, orchestrator.communicate()[0]
        time.sleep(0.05)
    child = int(pid_file.read_text())
    orchestrator.send_signal(signal.SIGTERM)
    out, _ = orchestrator.communicate(timeout=60)
    assert orchestrator.returncode != 0 and "[interrupted] stopping s" in out
    with pytest.raises(ProcessLookupError):  # the step's process is gone (reaped by the orchestrator)
        os.kill(child, 0)
    assert not (tmp_path / "work" / "steps" / "s" / "done.json").exists()


def test_a_second_invocation_on_the_same_work_folder_is_refused(tmp_path):
    work = tmp_path / "results" / "work"
    held = rp.hold_work_lock(work)
    try:
        with pytest.raises(SystemExit, match="another reproduction is running on"):
            rp.main(["--preset=smoke", f"--results_dir={tmp_path / 'results'}"])
    finally:
        held.close()
    again = rp.hold_work_lock(work)  # released with its file: the next invocation may run
    again.close()


def test_run_steps_rejects_bad_graphs(tmp_path):
    with pytest.raises(ValueError, match="duplicate step names"):
        run_steps([Step("x", _py("")), Step("x", _py(""))], tmp_path, 1)
    with pytest.raises(ValueError, match="unknown steps"):
        run_steps([Step("x", _py(""), deps=("nope",))], tmp_path, 1)


def test_ordering_verdicts_on_hand_made_numbers():
    main = {
        "bc": {"t1": [60, 70], "t2": [40, 50]},
        "kl": {"t1": [10, 20], "t2": [15, 25]},
        "none": {"t1": [10, 10], "t2": [60, 62]},
        "bc_only": {"t1": [80, 90], "t2": [70, 80]},
        "pretrained_multi": {"t1": [20.0], "t2": [30.0]},
        "pretrained_single": {"t1": [25.0], "t2": [10.0]},
    }
    v = {x.claim: x for x in ordering_verdicts(main, n_episodes=20)}
    kl = v["bc > kl"]
    assert kl.holds is True and kl.diff == pytest.approx(37.5) and kl.failing_tasks == ()
    assert kl.within_noise is False and "**bc > kl: holds beyond 2 SE**" in kl.text and kl.outcome == HOLDS
    assert v["bc > pretrain"].holds is None and "not measured" in v["bc > pretrain"].text
    # 55 vs 35.5; per-task SEs ~5-8 points (binomial over 2 x 20 episodes dominates) -> 2 SE ~14 < 19.5
    none = v["bc > none"]
    assert none.holds is True and none.diff == pytest.approx(19.5) and none.within_noise is False
    assert none.failing_tasks == ("t2",) and "Not ahead on t2" in none.text
    only = v["SODP (bc) > BC-only"]
    assert only.holds is False and only.diff == pytest.approx(-25.0) and only.failing_tasks == ("t1", "t2")
    assert "**SODP (bc) > BC-only: fails beyond 2 SE**" in only.text and only.outcome == FAILS
    # single evaluations: binomial SEs over 20 episodes make a 7.5-point gap noise
    multi = v["multi-task > single-task pre-training (before fine-tuning)"]
    assert multi.holds is True and multi.diff == pytest.approx(7.5) and multi.within_noise is True
    assert multi.failing_tasks == ("t1",)
    # ahead, but within noise: not a win
    assert multi.outcome == WITHIN_NOISE and f"{multi.claim}: within noise**" in multi.text
    # ties do not count as holding; a task only one side has is left out
    tie = compare("a > b", {"t1": [50.0], "t3": [90.0]}, {"t1": [50.0]}, n_episodes=20)
    assert tie.holds is False and tie.diff == 0 and "1 task(s)" in tie.text and "(a tie)" in tie.text
    assert tie.outcome == WITHIN_NOISE
    # 0% against 0% is still uncertain after a finite evaluation
    zero = compare("a > b", {"t1": [0.0, 0.0]}, {"t1": [0.0, 0.0]}, n_episodes=2)
    assert zero.within_noise is True and "2 standard errors = 0.0" not in zero.text


def test_report_from_finished_steps(tmp_path):
    import numpy as np

    p = PRESETS["smoke"]
    plan = build_plan(p, tuple(TABLES), tmp_path / "work")
    written = fabricate_step_outputs(plan, np.random.default_rng(0))
    status = run_steps(list(plan.steps.values()), plan.work, 2, log=lambda _: None)
    assert set(status.values()) == {"cached"}
    report = write_report(plan, tmp_path, status, elapsed_s=12.0)
    text = report.read_text()
    multi = plan.planners["multi"]
    pre = written[f"eval_{multi.step}__all"]["reach-v3"]["pc_success"]
    bc = written["eval_ft_reach-v3_multi_bc_seed0__reach-v3"]["reach-v3"]["pc_success"]
    assert f"| pre-trained, multi-task (no fine-tuning) | {pre:.1f} | {pre:.1f} |" in text
    assert f"| SODP: PPO + BC on own successes (`reg=bc`) | {bc:.1f} | {bc:.1f} |" in text
    single = plan.planners["single-reach-v3"]
    single_bc = written[f"eval_ft_reach-v3_{single.label}_bc_seed0__reach-v3"]["reach-v3"]["pc_success"]
    assert f"| SODP from the single-task planner (`reg=bc`) | {single_bc:.1f} | {single_bc:.1f} |" in text
    assert "**multi-task > single-task pre-training (after SODP fine-tuning): " in text
    titles = ("## Main table", "## Does the paper's ordering hold", "## Forgetting", "## Data quality")
    for title in (*titles, "## Lambda", "## Transfer", "## Adroit with point clouds", "## Learning curves"):
        assert title in text
    door_pre = written["eval_pretrain_adroit-door_first0.3_s50__door"]["door"]["pc_success"]
    door_ft = written["eval_ft_door_adroit-door_bc_seed0__door"]["door"]["pc_success"]
    assert f"| pre-trained point-cloud planner | {door_pre:.1f} | {door_pre:.1f} |" in text
    assert f"| SODP fine-tuned (`reg=bc`) | {door_ft:.1f} | {door_ft:.1f} |" in text
    assert "**SODP > the pre-trained planner on Adroit: " in text
    assert "**bc > pretrain: " in text and "**bc > kl: not measured**" in text
    # forgetting: the other task's score, and beside it the scored checkpoint's own task against the main
    # table's (a rerun of the fine-tune would show two different numbers)
    scored = written["eval_ft_reach-v3_multi_bc_seed0__all"]
    row = next(line for line in text.splitlines() if line.startswith("| reach-v3 |") and " / " in line)
    assert f"| {scored['drawer-close-v3']['pc_success']:.1f} |" in row
    assert f"| {scored['reach-v3']['pc_success']:.0f} / {bc:.0f} |" in row
    # 4 episodes per buffer, the halves 2 each
    assert "| reach-v3 | 4 ep, 2,000 tr," in text and "| 2 ep, 1,000 tr," in text
    assert (tmp_path / "learning_curve_reach-v3.png").stat().st_size > 1000
    assert (tmp_path / "metrics" / "ft_reach-v3_multi_bc_seed0.csv").exists()
    summary = json.loads((tmp_path / "results.json").read_text())
    assert summary["main"]["bc"]["reach-v3"] == [bc]
    assert {v["claim"] for v in summary["verdicts"]} >= {"bc > kl", "SODP (bc) > BC-only"}


def test_a_regulariser_that_never_applied_is_reported_as_a_no_op(tmp_path):
    """BC-only with an empty target buffer trained nothing: its cell says no-op (no number) and the verdict
    leaves that task out; SODP's cell keeps its number (its PPO term ran) and is marked."""
    import dataclasses

    import numpy as np

    p = dataclasses.replace(PRESETS["smoke"], variants=("bc", "bc_only"))
    plan = build_plan(p, ("main",), tmp_path / "work")
    no_op = ("ft_reach-v3_multi_bc_only_seed0", "ft_reach-v3_multi_bc_seed0")
    written = fabricate_step_outputs(plan, np.random.default_rng(1), no_op=no_op)
    status = run_steps(list(plan.steps.values()), plan.work, 2, log=lambda _: None)
    text = write_report(plan, tmp_path, status, elapsed_s=1.0).read_text()
    bc = written["eval_ft_reach-v3_multi_bc_seed0__reach-v3"]["reach-v3"]["pc_success"]
    no_op_cell = "no-op (1 of 1 finished seed: no success to imitate)"
    assert f"| BC only, no PPO (`objective=bc_only`) | {no_op_cell} | - |" in text
    assert f"| {bc:.1f} (BC no-op in 1 of 1 finished seed) | {bc:.1f} |" in text
    assert "**SODP (bc) > BC-only: not measured**" in text


def test_report_renders_again_from_results_json_alone(tmp_path, capsys):
    """results.json holds everything report.md shows: with the work folder, the report and the curves gone,
    the renderer and `--report_only` rebuild the same text (and the curves) from it."""
    import dataclasses
    import shutil

    import numpy as np

    from eval.reproduce_lib.render import render_report

    p = dataclasses.replace(PRESETS["smoke"], variants=("bc", "pretrain", "bc_only"))
    plan = build_plan(p, tuple(TABLES), tmp_path / "work")
    fabricate_step_outputs(plan, np.random.default_rng(2), no_op=("ft_reach-v3_multi_bc_only_seed0",))
    status = run_steps(list(plan.steps.values()), plan.work, 2, log=lambda _: None)
    text = write_report(plan, tmp_path, status, elapsed_s=34.5).read_text()
    assert "no-op (1 of 1 finished seed: no success to imitate)" in text
    assert "## Adroit with point clouds" in text
    pngs = sorted(png.name for png in tmp_path.glob("learning_curve_*.png"))
    assert pngs
    shutil.rmtree(plan.work)
    for name in (*pngs, "report.md"):
        (tmp_path / name).unlink()

    assert render_report(read_results(tmp_path)) == text
    assert rp.main(["--preset=smoke", "--report_only", f"--results_dir={tmp_path}"]) == 0
    assert "re-rendering from" in capsys.readouterr().out
    assert (tmp_path / "report.md").read_text() == text
    assert sorted(png.name for png in tmp_path.glob("learning_curve_*.png")) == pngs

    # a results.json from before it held the whole report is refused, not half rendered
    (tmp_path / "results.json").write_text(json.dumps({"preset": "smoke", "main": {}}))
    with pytest.raises(SystemExit, match="does not hold the whole report"):
        rp.main(["--preset=smoke", "--report_only", f"--results_dir={tmp_path}"])


def test_core_budget_and_no_back_filling(tmp_path):
    """A ready two-core step waits for a free pair of cores, and later one-core steps do not jump ahead."""
    times = tmp_path / "times"
    times.mkdir()

    def timed(name: str) -> list[str]:
        return _py(
            f"import time; t = time.time(); time.sleep(0.4); "
            f"open({str(times / name)!r}, 'w').write(f'{{t}} {{time.time()}}')"
        )

    steps = [Step("a", timed("a")), Step("b", timed("b"), slots=2), Step("c", timed("c"))]
    status = run_steps(steps, tmp_path / "work", slots=2, log=lambda _: None, poll_s=0.02)
    assert set(status.values()) == {"done"}
    (a0, a1), (b0, b1), (c0, c1) = ([float(x) for x in (times / n).read_text().split()] for n in "abc")
    assert b0 >= a1  # b needs both cores: it starts after a ends
    assert c0 >= b1  # c (one core) could have run beside a, but it does not jump ahead of b


def test_metrics_folder_holds_the_reported_runs_only(tmp_path):
    """A CSV of an earlier run (another variant, an older preset) does not survive the next report."""
    import numpy as np

    plan = build_plan(PRESETS["smoke"], ("main",), tmp_path / "work")
    fabricate_step_outputs(plan, np.random.default_rng(3))
    (tmp_path / "metrics").mkdir()
    (tmp_path / "metrics" / "ft_reach-v3_multi_kl_seed7.csv").write_text("iteration\n1\n")
    status = run_steps(list(plan.steps.values()), plan.work, 2, log=lambda _: None)
    text = write_report(plan, tmp_path, status, elapsed_s=1.0).read_text()
    kept = sorted(p.stem for p in (tmp_path / "metrics").glob("*.csv"))
    assert kept == sorted(s.name for s in plan.find(kind="finetune"))
    assert f"metrics/` ({len(kept)} CSV files" in text


@pytest.mark.parametrize("preset", ["cpu-small", "cpu-multitask"])
def test_committed_reports_render_again_unchanged(preset):
    """The committed results.json of each run preset re-renders to its committed report.md with today's
    renderer (results.json of an earlier version lacks the newer settings)."""
    from eval.reproduce_lib.render import render_report

    folder = REPO_ROOT / "eval" / "results" / preset
    assert render_report(read_results(folder)) == (folder / "report.md").read_text()


def test_core_only_runs_the_core_comparison_and_what_it_needs(tmp_path):
    p = PRESETS["cpu-small"]
    plan = build_plan(p, ("main",), tmp_path / "work")
    steps = rp.core_steps(plan)
    kinds = {
        k: [s for s in steps if s.meta["kind"] == k] for k in ("sac", "data", "pretrain", "finetune", "eval")
    }
    assert {k: len(v) for k, v in kinds.items()} == {
        "sac": 4,
        "data": 1,
        "pretrain": 1,
        "finetune": 27,
        "eval": 29,
    }
    assert {s.meta["variant"] for s in kinds["finetune"]} == {"bc", "none", "bc_only"}
    assert all(s.meta["steps"] == p.sac_steps for s in kinds["sac"])  # the data runs, not the SAC baselines
    names = {s.name for s in steps}
    assert all(set(s.deps) <= names for s in steps)  # every dependency is in the selection
    assert [s.name for s in steps] == [s.name for s in plan.steps.values() if s.name in names]  # plan order


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_every_multi_task_fine_tune_gives_each_task_an_env(preset, tmp_path):
    """The fine-tuner refuses fewer envs than tasks: a multi-task run asks for at least one env per task."""
    plan = build_plan(PRESETS[preset], ("main", "multitask"), tmp_path / "work")
    runs = [s for s in plan.steps.values() if s.name.startswith("ftmt_")]
    for s in runs:
        n_tasks = len(next(a for a in s.cmd if a.startswith("--env.task=")).split("=", 1)[1].split(","))
        n_envs = int(next(a for a in s.cmd if a.startswith("--finetune.n_envs=")).split("=", 1)[1])
        assert n_envs >= n_tasks, (s.name, n_envs, n_tasks)
    if preset == "cpu-mt10":
        assert len(runs) == 1 and "--finetune.n_envs=10" in runs[0].cmd
