"""The reproduction's committed ledger and its executors: a run stopped after any step continues in a fresh
clone of the repository without redoing a finished step, stale and half-written entries are redone, the
report renders from the ledger alone, and `--executor=ray` runs a plan on a local Ray instance.

The plans here are tiny `python -c` steps (and the smoke preset's plan with made-up outputs); no CLI runs.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import fabricate_step_outputs

from eval import reproduce as rp
from eval.reproduce_lib.ledger import Ledger
from eval.reproduce_lib.presets import MT10, PRESETS
from eval.reproduce_lib.steps import Step, restore_finished, run_steps, step_dir, step_hashes
from eval.reproduce_lib.tables import build_plan

REPO_ROOT = Path(__file__).resolve().parents[1]

ORDER = ["a", "b", "c", "d"]


def _git(repo: Path, *args: str) -> str:
    return subprocess.run(["git", "-C", str(repo), *args], check=True, capture_output=True, text=True).stdout


def _repo(path: Path) -> Path:
    path.mkdir(parents=True)
    _git(path, "init", "-q", "-b", "main")
    _git(path, "config", "user.email", "ci@example.com")
    _git(path, "config", "user.name", "ci")
    (path / ".gitignore").write_text("work/\n")
    _git(path, "add", ".gitignore")
    _git(path, "commit", "-q", "-m", "init")
    return path


def _plan(results: Path, counter: Path) -> list[Step]:
    """a -> b -> c and a -> d. a's output is not kept by the ledger (like a SAC buffer); b's is (like the
    planner); c and d keep a small result (like an evaluation)."""
    work = results / "work"

    def out(name: str) -> str:
        return str(step_dir(work, name) / "out.txt")

    def cmd(name: str, reads: str | None, value: str) -> list[str]:
        code = f"open({str(counter)!r}, 'a').write('{name}\\n'); "
        code += f"v = open({reads!r}).read() + '{value}'; " if reads else f"v = '{value}'; "
        code += f"open({out(name)!r}, 'w').write(v)"
        return [sys.executable, "-c", code]

    return [
        Step("a", cmd("a", None, "1"), provides=("out.txt",)),
        Step("b", cmd("b", out("a"), "2"), deps=("a",), keep=("out.txt",), provides=("out.txt",)),
        Step("c", cmd("c", out("b"), "3"), deps=("b",), keep=("out.txt",)),
        Step("d", cmd("d", out("a"), "4"), deps=("a",), keep=("out.txt",)),
    ]


def _runs(counter: Path) -> list[str]:
    return counter.read_text().split() if counter.exists() else []


def _stop_after(k: int):
    """A log callback that interrupts the run (as Ctrl-C or SIGTERM would) once k steps have finished."""
    finished = []

    def log(line: str) -> None:
        if line.startswith("[done]"):
            finished.append(line)
            if len(finished) == k:
                raise KeyboardInterrupt

    return log


@pytest.mark.parametrize("stop_after", [0, 1, 2, 3, 4])
def test_a_stopped_run_continues_in_a_fresh_clone_without_redoing_a_finished_step(tmp_path, stop_after):
    origin = _repo(tmp_path / "origin")
    results = origin / "results"
    counter = tmp_path / "runs.txt"  # outside both clones: the commands are the same in each
    ledger = Ledger(results / "steps", commit=True, log=lambda _: None)
    try:
        if stop_after:  # 0: stopped before its first step finished
            run_steps(
                _plan(results, counter),
                results / "work",
                1,
                ledger=ledger,
                log=_stop_after(stop_after),
                poll_s=0.02,
            )
    except KeyboardInterrupt:
        pass
    finished = ORDER[:stop_after]
    assert _runs(counter) == finished
    # each finished step is its own commit, holding only its entry
    log = _git(origin, "log", "--format=%s")
    subjects = [line for line in log.splitlines() if line.startswith("reproduce")]
    expected = [f"reproduce results: {n} finished" for n in reversed(finished)]
    assert [s.split(" (")[0] for s in subjects] == expected

    clone = tmp_path / "clone"
    subprocess.run(["git", "clone", "-q", str(origin), str(clone)], check=True)
    assert not (clone / "results" / "work").exists()  # the work folder is never committed
    before = len(_runs(counter))
    steps = _plan(clone / "results", counter)
    status = run_steps(
        steps,
        clone / "results" / "work",
        1,
        log=lambda _: None,
        poll_s=0.02,
        ledger=Ledger(clone / "results" / "steps", commit=True, log=lambda _: None),
    )
    reran = _runs(counter)[before:]
    # nothing finished runs as itself again; `a` runs again only to give a still-pending dependent its
    # uncommitted output
    pending = [n for n in ORDER if n not in finished]
    needs_a = "a" in finished and any(n in pending for n in ("b", "d"))
    assert sorted(reran) == sorted(pending + (["a"] if needs_a else []))
    assert status["a"] == ("rebuilt" if needs_a else "cached" if "a" in finished else "done")
    for name in ORDER:
        if name != "a":
            assert status[name] == ("cached" if name in finished else "done")
    # the outputs chain through restored and rebuilt steps
    work = clone / "results" / "work"
    assert (step_dir(work, "c") / "out.txt").read_text() == "123"
    assert (step_dir(work, "d") / "out.txt").read_text() == "14"
    # the clone's ledger has every step, a rebuilt step's entry unchanged from the original run
    for name in ORDER:
        assert Ledger(clone / "results" / "steps").entry(name)["hash"] == step_hashes(steps, work)[name]
    assert _git(clone, "status", "--porcelain") == ""  # every entry committed, nothing left over


def test_config_hashes_do_not_depend_on_where_the_clone_lives(tmp_path):
    """The real cpu-mt10 plan built in two places has the same hashes (paths are placeholders), and an edited
    preset value changes the hash of the steps it reaches and only those."""
    import dataclasses

    p = PRESETS["cpu-mt10"]
    tables = ("main", "multitask", "forgetting")
    here = build_plan(p, tables, REPO_ROOT / "eval" / "results" / p.name / "work")
    there = build_plan(p, tables, tmp_path / "elsewhere" / "work")
    h_here = step_hashes(list(here.steps.values()), here.work)
    assert h_here == step_hashes(list(there.steps.values()), there.work)
    edited = build_plan(dataclasses.replace(p, pretrain_steps=p.pretrain_steps + 1), tables, here.work)
    h_edit = step_hashes(list(edited.steps.values()), edited.work)
    sac_and_data = [n for n in h_here if n.startswith(("sac_", "eval_sac_", "data_"))]
    assert sac_and_data and all(h_edit[n] == h_here[n] for n in sac_and_data)
    downstream = [n for n in h_edit if n not in h_here or h_edit[n] != h_here[n]]
    assert all(n.startswith(("pretrain_", "ft", "eval_ft", "eval_pretrain")) for n in downstream)
    assert len(downstream) == len(edited.steps) - len(sac_and_data)


def test_the_committed_cpu_mt10_ledger_matches_todays_plan():
    """Every entry of the committed cpu-mt10 ledger carries the config hash its step has in today's plan: a
    change to a step's command (a flag, a path, where a script lives) would make finished steps run again."""
    p = PRESETS["cpu-mt10"]
    results = REPO_ROOT / "eval" / "results" / p.name
    plan = build_plan(p, ("main", "multitask", "forgetting"), results / "work")
    hashes = step_hashes(list(plan.steps.values()), plan.work)
    done = (results / "steps").glob("*/done.json")
    entries = {d.parent.name: json.loads(d.read_text())["hash"] for d in done}
    assert entries  # the ledger is committed
    assert {name: hashes.get(name) for name in entries} == entries


def test_stale_and_half_written_entries_are_redone(tmp_path):
    results = tmp_path / "results"
    counter = tmp_path / "runs.txt"
    ledger = Ledger(results / "steps", log=lambda _: None)
    steps = _plan(results, counter)
    assert set(run_steps(steps, results / "work", 1, ledger=ledger, log=lambda _: None).values()) == {"done"}
    import shutil

    shutil.rmtree(results / "work")  # as in a fresh clone
    # c's entry was written for another command (a preset edited since); d's copy was interrupted
    entry = ledger.folder("c") / "done.json"
    entry.write_text(json.dumps({**json.loads(entry.read_text()), "hash": "0" * 20}))
    (ledger.folder("d") / "done.json").unlink()
    logs: list[str] = []
    status = run_steps(steps, results / "work", 1, ledger=ledger, log=logs.append, poll_s=0.02)
    assert status == {"a": "rebuilt", "b": "cached", "c": "done", "d": "done"}
    assert _runs(counter) == ORDER + ["a", "c", "d"]
    assert any(line.startswith("[stale] c") for line in logs)
    assert ledger.entry("c")["hash"] == step_hashes(steps, results / "work")["c"]
    assert ledger.entry("d") is not None


def test_the_report_renders_from_the_ledger_alone(tmp_path):
    """The smoke plan's made-up outputs go into the ledger; with the work folder gone (a fresh clone), the
    restored steps give the same report: evaluation summaries, metrics and buffer statistics all kept."""
    import shutil

    import numpy as np

    from eval.reproduce_lib.report import write_report

    plan = build_plan(PRESETS["smoke"], ("main", "forgetting"), tmp_path / "work")
    fabricate_step_outputs(plan, np.random.default_rng(0))
    steps = list(plan.steps.values())
    ledger = Ledger(tmp_path / "steps", log=lambda _: None)
    logs: list[str] = []
    status = run_steps(steps, plan.work, 2, ledger=ledger, log=logs.append)
    assert set(status.values()) == {"cached"}
    assert sum(line.startswith("[recorded]") for line in logs) == len(steps)
    before = write_report(plan, tmp_path, status, elapsed_s=1.0).read_text()
    summary = ledger.folder("eval_ft_reach-v3_multi_bc_seed0__reach-v3") / "out" / "eval_summary.json"
    kept = json.loads(summary.read_text())
    assert "video_paths" not in json.dumps(kept) and kept["per_group"]["reach-v3"]["pc_success"] >= 0

    shutil.rmtree(plan.work)
    restore_finished(steps, plan.work, ledger)
    after = write_report(plan, tmp_path, status, elapsed_s=1.0).read_text()

    def body(text: str) -> list[str]:  # the generation time and the ledger line differ
        return [line for line in text.splitlines() if not line.startswith(("Generated", "- Ledger"))]

    assert body(after) == body(before)
    assert "| reach-v3 | 4 ep, 2,000 tr," in after  # from buffer_stats.json: the buffer itself is gone
    assert not any((step_dir(plan.work, s.name) / "out" / "reach-v3.npz").exists() for s in steps)
    assert "- Ledger: " in after and f"{len(steps)} finished steps" in after


def test_ray_executor_runs_a_tiny_plan_on_a_local_instance(tmp_path):
    from eval.reproduce_lib.executors import RayExecutor

    results = tmp_path / "results"
    counter = tmp_path / "runs.txt"
    steps = _plan(results, counter)
    steps.append(Step("e", [sys.executable, "-c", "raise SystemExit(5)"], deps=("c",)))
    steps.append(Step("f", [sys.executable, "-c", "pass"], deps=("e",)))
    executor = RayExecutor(num_cpus=2)
    try:
        assert executor.cluster_cpus() == 2
        logs: list[str] = []
        status = run_steps(
            steps,
            results / "work",
            2,
            ledger=Ledger(results / "steps", log=lambda _: None),
            executor=executor,
            log=logs.append,
            poll_s=0.05,
        )
    finally:
        executor.close()
    assert status == {"a": "done", "b": "done", "c": "done", "d": "done", "e": "failed", "f": "skipped"}
    assert sorted(_runs(counter)) == ORDER
    assert (step_dir(results / "work", "c") / "out.txt").read_text() == "123"
    assert any("[FAILED] e (exit 5)" in line for line in logs)
    assert Ledger(results / "steps").entry("d")["name"] == "d"


def _alive(pid: int) -> bool:
    """Whether `pid` runs (a killed orphan may stay a zombie until its new parent reaps it)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_a_ray_worker_killed_mid_step_is_redone_from_a_clean_folder(tmp_path):
    """SIGKILL the Ray worker running step `a` while its command runs: Ray runs the task again, which ends
    the orphaned command and removes what it wrote first; `a` finishes once, with its whole output and
    nothing of the killed attempt's, its dependent `b` reads that output, and the ledger commits each step
    once."""
    import contextlib
    import os
    import signal
    import threading

    from eval.reproduce_lib.executors import RayExecutor

    repo = _repo(tmp_path / "repo")
    results, attempts = repo / "results", tmp_path / "attempts"
    attempts.mkdir()
    out_a, out_b = step_dir(results / "work", "a") / "out", step_dir(results / "work", "b") / "out.txt"
    code_a = (
        "import os, pathlib, time\n"
        f"attempts, out = pathlib.Path({str(attempts)!r}), pathlib.Path({str(out_a)!r})\n"
        "n = len(list(attempts.iterdir()))\n"
        "out.mkdir()\n"  # a leftover out/ of the killed attempt would make this fail
        "(out / 'partial.txt').write_text('half')\n"
        "(attempts / str(n)).write_text(f'{os.getpid()} {os.getppid()}')\n"  # the command, its Ray worker
        "if n == 0:\n"
        "    time.sleep(3600)\n"  # the first attempt is killed here
        "(out / 'partial.txt').unlink()\n"
        "(out / 'whole.txt').write_text('whole')\n"
    )
    code_b = f"open({str(out_b)!r}, 'w').write(open({str(out_a / 'whole.txt')!r}).read() + '!')"
    steps = [
        Step("a", [sys.executable, "-c", code_a], keep=("out",), provides=("out",)),
        Step("b", [sys.executable, "-c", code_b], deps=("a",), keep=("out.txt",)),
    ]
    killed: list[int] = []

    def kill_first_attempt() -> None:
        first = attempts / "0"
        for _ in range(6000):  # until the first attempt has started (bounded at 10 min)
            if first.exists() and first.read_text().count(" ") == 1:
                command, worker = map(int, first.read_text().split())
                killed.extend((command, worker))
                os.kill(worker, signal.SIGKILL)
                return
            threading.Event().wait(0.1)

    killer = threading.Thread(target=kill_first_attempt, daemon=True)
    executor = RayExecutor(num_cpus=2)
    try:
        killer.start()
        logs: list[str] = []
        status = run_steps(
            steps,
            results / "work",
            2,
            ledger=Ledger(results / "steps", commit=True, log=lambda _: None),
            executor=executor,
            log=logs.append,
            poll_s=0.05,
        )
        running = [pid for pid in killed if _alive(pid)]
    finally:
        executor.close()
        killer.join(timeout=1)
        for pid in killed[:1]:  # a failed run must not leave the sleeping command behind
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
    assert killed, "the first attempt of `a` never started: nothing was killed"
    assert status == {"a": "done", "b": "done"}, logs
    assert sorted(p.name for p in attempts.iterdir()) == ["0", "1"]  # killed once, redone once
    assert running == []  # the orphaned command was ended too
    assert sorted(p.name for p in out_a.iterdir()) == ["whole.txt"]
    assert sorted(p.name for p in (results / "steps" / "a" / "out").iterdir()) == ["whole.txt"]
    assert out_b.read_text() == "whole!"
    assert [line.split()[1] for line in logs if line.startswith("[done]")] == ["a", "b"]
    for name in ("a", "b"):
        commits = _git(repo, "log", "--format=%s", "--", f"results/steps/{name}").splitlines()
        assert len(commits) == 1 and commits[0].startswith(f"reproduce results: {name} finished"), commits


def test_reproduce_cli_takes_the_executor_and_ledger_flags(tmp_path, capsys):
    with pytest.raises(SystemExit):
        rp.main(["--preset=smoke", "--executor=slurm"])
    assert "invalid choice: 'slurm'" in capsys.readouterr().err
    assert rp.main(["--preset=smoke", "--dry_run", "--executor=ray", f"--results_dir={tmp_path}"]) == 0
    assert "steps would run (0 cached)" in capsys.readouterr().out


def test_cpu_mt10_plan_follows_its_preset():
    """10 SAC data runs that are also the SAC row (evaluated right after them, no separate baseline runs),
    one planner, 3 core variants x 10 tasks x 2 seeds, one multi-task fine-tune (one seed), and forgetting
    for SODP on the 3 chosen tasks and seed 0 only."""
    import dataclasses

    p = PRESETS["cpu-mt10"]
    plan = build_plan(p, ("main", "multitask", "forgetting"), Path("/nonexistent/work"))
    names = list(plan.steps)
    sac = plan.find(kind="sac")
    assert sorted(s.meta["task"] for s in sac) == sorted(MT10) and {s.meta["steps"] for s in sac} == {40_000}
    sac_evals = [n for n in names if n.startswith("eval_sac_")]
    assert len(sac_evals) == 10
    assert max(names.index(n) for n in sac_evals) < names.index("data_multi_first0.5")
    assert len(plan.planners) == 1 and plan.planners["multi"].steps == 20_000
    runs = plan.find(kind="finetune")
    assert len(runs) == 60 and {s.meta["variant"] for s in runs} == {"bc", "none", "bc_only"}
    assert [s.meta["seed"] for s in plan.find(kind="finetune_multi")] == [0]
    forgetting = [n for n in names if n.startswith("eval_ft_") and n.endswith("__all")]
    assert sorted(forgetting) == sorted(
        f"eval_ft_{t}_multi_bc_seed0__all" for t in ("reach-v3", "drawer-close-v3", "window-open-v3")
    )
    # the 9 other tasks, and the fine-tuned task first: its score shows whether the checkpoint is a rerun
    for n in forgetting:
        tasks, run = plan.steps[n].meta["tasks"], plan.steps[n].meta["model"]
        assert len(set(tasks)) == 10 and tasks[0] == plan.steps[run].meta["task"]
    # without the preset's restrictions: every main run is evaluated on the others, and the SAC row is a
    # separate 100k-step run per task
    both_seeds = build_plan(
        dataclasses.replace(p, forgetting_seeds=(0, 1)), ("main", "forgetting"), Path("/nonexistent/work")
    )
    assert sum(n.endswith("_multi_bc_seed1__all") for n in both_seeds.steps) == 3
    loose = dataclasses.replace(
        p, forgetting_tasks=None, forgetting_variants=None, forgetting_seeds=None, sac_baseline_steps=None
    )
    loose_plan = build_plan(loose, ("main", "forgetting"), Path("/nonexistent/work"))
    assert sum(n.startswith("eval_ft_") and n.endswith("__all") for n in loose_plan.steps) == 60
    assert {s.meta["steps"] for s in loose_plan.find(kind="sac")} == {40_000, 100_000}
    # the ledger keeps the planner and its data, not the fine-tuned checkpoints or the SAC buffers
    assert plan.steps["pretrain_multi_first0.5_s20000"].keep == ("out/checkpoints/last/pretrained_model",)
    assert plan.steps["data_multi_first0.5"].keep == ("out",) and plan.steps["data_multi_last0.5"].keep == ()
    assert "model.safetensors" in runs[0].provides[0] and all("checkpoints" not in k for k in runs[0].keep)
    # except the multi-task fine-tune's: it costs as much as the per-task runs together
    assert plan.find(kind="finetune_multi")[0].keep[-1] == "out/checkpoints/last/pretrained_model"


@pytest.mark.parametrize("rerun_repeats_it", [True, False])
def test_a_rebuilt_step_that_does_not_repeat_its_recorded_run_is_reported(tmp_path, rerun_repeats_it):
    """A fine-tune rebuilt on other numerics is a new run: its dependents' log says so, and a rerun that
    differs only in timing columns is not flagged."""
    results = tmp_path / "results"
    work = results / "work"
    counter = tmp_path / "runs.txt"
    csv_path = step_dir(work, "ft") / "out" / "metrics.csv"
    ckpt = csv_path.with_name("ckpt.txt")  # what the dependent reads; the ledger does not keep it
    # the success column follows the number of times the command ran; the timing column always differs
    success = "1" if rerun_repeats_it else "len(open(c).read().split())"
    code = (
        f"import os, random; c = {str(counter)!r}; open(c, 'a').write('ft\\n'); "
        f"os.makedirs({str(csv_path.parent)!r}, exist_ok=True); "
        f"open({str(csv_path)!r}, 'w').write('iteration,success_rate,env_steps_per_s\\n0,%s,%f\\n' "
        f"% ({success}, random.random())); open({str(ckpt)!r}, 'w').write('weights')"
    )
    read = f"open({str(ckpt)!r}).read()"
    steps = [
        Step("ft", [sys.executable, "-c", code], keep=("out/metrics.csv",), provides=("out/ckpt.txt",)),
        Step("eval", [sys.executable, "-c", read], deps=("ft",)),
    ]
    ledger = Ledger(results / "steps", log=lambda _: None)
    run_steps(steps[:1], work, 1, ledger=ledger, log=lambda _: None, poll_s=0.02)
    import shutil

    shutil.rmtree(work)  # a fresh clone: the ledger has ft's metrics, not the checkpoint eval reads
    logs: list[str] = []
    status = run_steps(steps, work, 1, ledger=ledger, log=logs.append, poll_s=0.02)
    assert status == {"ft": "rebuilt", "eval": "done"}
    flagged = [line for line in logs if "differ from the ledger's copy" in line]
    marker = step_dir(work, "ft") / "rebuilt_differs.json"
    if rerun_repeats_it:
        assert flagged == [] and not marker.exists()
    else:
        assert len(flagged) == 1 and "out/metrics.csv" in flagged[0]
        assert json.loads(marker.read_text()) == {"differs_from_ledger": ["out/metrics.csv"]}


def test_a_ray_step_command_records_its_own_process_group_before_it_runs(tmp_path):
    """The record is the child's own (no parent writes it), and the command runs under the recorded pid, so
    the next attempt's `_end_attempt` finds and ends it even when the worker died right after the fork."""
    import os
    import subprocess
    import time

    from eval.reproduce_lib.executors import ATTEMPT, _end_attempt, _running, recorded

    marker = tmp_path / "started"
    code = f"import pathlib, time; pathlib.Path({str(marker)!r}).write_text('x'); time.sleep(600)"
    cmd = recorded([sys.executable, "-c", code], tmp_path / ATTEMPT)
    proc = subprocess.Popen(cmd, start_new_session=True)
    try:
        deadline = time.monotonic() + 300
        while not marker.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert json.loads((tmp_path / ATTEMPT).read_text()) == {"pgid": proc.pid}
        assert os.getpgid(proc.pid) == proc.pid
        cmdline = Path(f"/proc/{proc.pid}/cmdline").read_bytes().split(b"\0")
        assert cmdline[:2] == [sys.executable.encode(), b"-c"]  # the command itself, not a shell around it
        _end_attempt(tmp_path)
        proc.wait(timeout=60)
        assert not _running(proc.pid) and not (tmp_path / ATTEMPT).exists()
    finally:
        if proc.poll() is None:
            proc.kill()
