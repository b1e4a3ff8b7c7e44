"""`python -m eval.eval_agreement` pairs a fine-tune's last in-loop evaluation with lerobot-eval's score of
its checkpoint, from a work folder (lerobot-eval's eval_info.json) or from the committed ledger (its
eval_summary.json), and skips checkpoints scored on several tasks."""

from __future__ import annotations

import json
from pathlib import Path

from eval.eval_agreement import main, pairs


def _fine_tune(steps: Path, name: str, in_loop: float, episodes: int) -> None:
    run = steps / name
    (run / "out").mkdir(parents=True)
    (run / "done.json").write_text("{}")
    (run / "out" / "metrics.csv").write_text(
        "iteration,eval_success_rate,eval_episodes\n0,0.1,10\n1,,\n2," + f"{in_loop},{episodes}\n"
    )


def _lerobot_eval(steps: Path, name: str, file: str, groups: dict[str, tuple[float, int]]) -> None:
    ev = steps / name
    (ev / "out").mkdir(parents=True)
    (ev / "done.json").write_text("{}")
    per_group = {g: {"pc_success": pc, "n_episodes": n} for g, (pc, n) in groups.items()}
    (ev / "out" / file).write_text(json.dumps({"per_group": per_group}))


def test_pairs_read_the_ledger_and_the_work_folder_alike(tmp_path, capsys):
    steps = tmp_path / "steps"
    _fine_tune(steps, "ft_reach_bc_seed0", 0.4, 50)
    _lerobot_eval(steps, "eval_ft_reach_bc_seed0__reach", "eval_summary.json", {"reach": (30.0, 50)})
    _fine_tune(steps, "ft_drawer_bc_seed0", 0.9, 50)
    _lerobot_eval(steps, "eval_ft_drawer_bc_seed0__drawer", "eval_info.json", {"drawer": (96.0, 50)})
    # scored on two tasks (a forgetting evaluation): another protocol, left out
    two = {"a": (1.0, 50), "b": (2.0, 50)}
    _lerobot_eval(steps, "eval_ft_drawer_bc_seed0__all", "eval_summary.json", two)
    # no lerobot-eval of its checkpoint: left out
    _fine_tune(steps, "ft_push_bc_seed0", 0.0, 50)
    # a sweep's run (eval/finetune_sweep.py), its evaluation named eval_<run>; the arm "bc" is not "bc_eps"
    _fine_tune(steps, "ft_bc_eps_door_seed0", 0.5, 50)
    _lerobot_eval(steps, "eval_ft_bc_eps_door_seed0", "eval_summary.json", {"door": (70.0, 50)})
    _fine_tune(steps, "ft_bc_door_seed0", 0.2, 50)

    found = {p["run"]: p for p in pairs(tmp_path)}
    assert sorted(found) == ["ft_bc_eps_door_seed0", "ft_drawer_bc_seed0", "ft_reach_bc_seed0"]
    door = found["ft_bc_eps_door_seed0"]
    assert (door["in_loop"], door["lerobot_eval"]) == (50, 70)
    reach = found["ft_reach_bc_seed0"]
    got = (reach["in_loop"], reach["in_loop_n"], reach["lerobot_eval"], reach["lerobot_eval_n"])
    assert got == (40, 50, 30, 50)
    assert found["ft_drawer_bc_seed0"]["lerobot_eval"] == 96.0

    assert main(["--work", str(tmp_path)]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    # +10 on reach, -6 on drawer, -20 on door (2 SE of 50 episodes each at 60%: 19.6 points)
    assert last.startswith("3 checkpoints: mean difference -5.3 points, mean |difference| 12.0;")
    assert last.endswith("within 2 standard errors: 2 of 3")


def test_a_folder_without_pairs_says_so(tmp_path, capsys):
    assert main(["--work", str(tmp_path)]) == 1
    assert f"no fine-tune run with both evaluations under {tmp_path}" in capsys.readouterr().out
