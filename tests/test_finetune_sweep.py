"""`python -m eval.finetune_sweep`: the env of every fine-tune and lerobot-eval (`--env`, `--env_flags`), and
a whole sweep on LeRobot's PushT with a tiny DiffusionPolicy: fine-tunes, lerobot-eval of each, the
report with PushT's coverage measure, and a learning-rate-0 control that leaves the weights as they were."""

from __future__ import annotations

import json
import shutil
import subprocess

import pytest
from safetensors.torch import load_file
from test_finetune_pusht import save_tiny_pusht_checkpoint

from eval import finetune_sweep
from eval.finetune_sweep import CHECKPOINT
from eval.reproduce_lib.steps import step_dir

TASK = "PushT-v0"


def commands(argv: list[str], tmp_path) -> dict[str, list[str]]:
    args, arms, common = finetune_sweep.parse_args(argv)
    return {s.name: s.cmd for s in finetune_sweep.build_steps(args, arms, common, tmp_path / "work")}


def test_env_and_env_flags_reach_every_finetune_and_evaluation(tmp_path):
    base = ["--policy_path=ckpt", "--tasks=reach-v3", "--arm", "bc=--finetune.reg=bc", "--results_dir=out"]
    cmds = commands([*base, "--env_flags=--env.split_state=true"], tmp_path)
    finetune, evaluation = cmds["ft_bc_reach-v3_seed0"], cmds["eval_ft_bc_reach-v3_seed0"]
    for cmd in (finetune, evaluation, cmds["eval_pretrained_reach-v3"]):
        assert {"--env.type=metaworld_state", "--env.task=reach-v3", "--env.split_state=true"} <= set(cmd)
    assert "--env.render_frames=false" in evaluation and "--env.render_frames=false" not in finetune
    cmds = commands([*base[:1], f"--tasks={TASK}", *base[2:], "--env=pusht"], tmp_path)
    for cmd in cmds.values():
        assert {
            "--env.type=pusht",
            "--env.obs_type=environment_state_agent_pos",
            f"--env.task={TASK}",
        } <= set(cmd)
        assert not any(flag.startswith("--env.render") for flag in cmd)


def test_the_pretrained_row_samples_with_the_fine_tuned_chains_ddim_steps(tmp_path):
    """A fine-tuned checkpoint samples with --finetune.ddim_steps, so the starting point is scored with the
    same count, not the checkpoint's own."""
    base = ["--policy_path=ckpt", "--tasks=reach-v3", "--arm", "lr0=--finetune.lr=0", "--results_dir=out"]
    steps_flags = lambda cmd: [f for f in cmd if f.startswith("--policy.num_inference_steps")]  # noqa: E731
    default = commands(base, tmp_path)
    assert steps_flags(default["eval_pretrained_reach-v3"]) == ["--policy.num_inference_steps=5"]
    assert steps_flags(default["eval_ft_lr0_reach-v3_seed0"]) == []
    given = commands([*base, "--", "--finetune.ddim_steps=8"], tmp_path)
    assert steps_flags(given["eval_pretrained_reach-v3"]) == ["--policy.num_inference_steps=8"]
    assert "--finetune.ddim_steps=8" in given["ft_lr0_reach-v3_seed0"]
    own = commands([*base, "--", "--finetune.ddim_steps=null"], tmp_path)
    assert steps_flags(own["eval_pretrained_reach-v3"]) == []
    # with no --finetune.ddim_steps the chain takes the planner's steps, as overridden for every run
    own = commands([*base, "--", "--finetune.ddim_steps=null", "--policy.num_inference_steps=7"], tmp_path)
    assert steps_flags(own["eval_pretrained_reach-v3"]) == ["--policy.num_inference_steps=7"]
    given = commands([*base, "--", "--policy.num_inference_steps=7"], tmp_path)
    assert steps_flags(given["eval_pretrained_reach-v3"]) == ["--policy.num_inference_steps=5"]


def test_the_pretrained_row_takes_the_policy_flags_every_fine_tune_is_saved_with(tmp_path):
    base = ["--policy_path=ckpt", "--tasks=reach-v3", "--arm", "bc=--finetune.reg=bc", "--results_dir=out"]
    cmds = commands([*base, "--", "--policy.n_action_steps=8", "--finetune.lr=1e-5"], tmp_path)
    pre = cmds["eval_pretrained_reach-v3"]
    assert "--policy.n_action_steps=8" in pre and "--policy.n_action_steps=8" in cmds["ft_bc_reach-v3_seed0"]
    assert not any(f.startswith("--finetune.") for f in pre)
    assert [f for f in pre if f.startswith("--policy.path")] == ["--policy.path=ckpt"]


def git(repo, *args: str) -> str:
    return subprocess.run(["git", "-C", str(repo), *args], check=True, capture_output=True, text=True).stdout


def test_a_pusht_sweep_reports_success_coverage_and_a_learning_rate_0_control(tmp_path):
    ckpt = save_tiny_pusht_checkpoint(tmp_path / "pretrained")
    repo = tmp_path / "repo"
    repo.mkdir()
    git(repo, "init", "-q", "-b", "main")
    git(repo, "config", "user.email", "ci@example.com")
    git(repo, "config", "user.name", "ci")
    out = repo / "sweep"
    argv = [
        f"--policy_path={ckpt}", "--env=pusht", "--env_flags=--env.episode_length=16", f"--tasks={TASK}",
        "--seeds=0", "--arm", "ppo=--finetune.lr=1e-2", "--arm", "lr0=--finetune.lr=0",
        f"--results_dir={out}", "--commit", "--total_env_steps=128", "--eval_episodes=4",
        "--curve_episodes=4", "--curve_every=1", "--parallel=2",
        "--", "--finetune.n_envs=4", "--finetune.async_envs=false", "--finetune.n_init_episodes=4",
        "--finetune.minibatch_size=16", "--finetune.update_epochs=1", "--finetune.critic_warmup_iterations=0",
        "--finetune.final_eval_episodes=4", "--finetune.target_kl=null", "--finetune.reg=none",
    ]  # fmt: skip
    assert finetune_sweep.main(argv) == 0
    results = json.loads((out / "results.json").read_text())
    for arm in ("ppo", "lr0"):
        assert len(results["arms"][arm][TASK]) == 1
        (coverage,) = results["max_reward"][arm][TASK]
        assert 0.0 <= coverage <= 100.0
        info = json.loads(
            (step_dir(out / "work", f"eval_ft_{arm}_{TASK}_seed0") / "out" / "eval_info.json").read_text()
        )
        assert coverage == pytest.approx(100 * info["overall"]["avg_max_reward"])
        assert results["curves"][arm][TASK]["0"], arm  # in-training evaluations were recorded
    assert results["max_reward"]["pretrained"][TASK][0] >= 0.0
    report = (out / "report.md").read_text()
    assert "## Average max reward (%)" in report and "**lr0 > pre-trained:" in report
    assert "Wall minutes per fine-tune run (at most 2 at once in the last invocation): ppo " in report
    # the control's weights are the pre-trained ones; PPO's moved
    before = load_file(ckpt / "model.safetensors")

    def moved(arm: str) -> float:
        model = (
            step_dir(out / "work", f"ft_{arm}_{TASK}_seed0")
            / "out"
            / "checkpoints"
            / "last"
            / "pretrained_model"
        )
        after = load_file(model / "model.safetensors")
        return max((after[k] - before[k]).abs().max().item() for k in before)

    assert moved("lr0") == 0.0 and moved("ppo") > 0.0

    # every step's compact results are committed; a fresh clone reports them and reruns nothing
    names = [f"eval_pretrained_{TASK}"] + [
        f"{k}ft_{a}_{TASK}_seed0" for a in ("ppo", "lr0") for k in ("", "eval_")
    ]
    for name in names:
        assert git(repo, "log", "--format=%s", "--", f"sweep/steps/{name}").strip(), name
    clone = tmp_path / "clone"
    subprocess.run(["git", "clone", "-q", str(repo), str(clone)], check=True)
    fresh = [a.replace(str(out), str(clone / "sweep")) for a in argv]
    assert (
        finetune_sweep.main([*fresh[: fresh.index("--")], "--report_only", *fresh[fresh.index("--") :]]) == 0
    )
    again = json.loads((clone / "sweep" / "results.json").read_text())
    for key in ("pretrained", "arms", "max_reward", "curves"):
        assert again[key] == results[key], key
    assert finetune_sweep.main(fresh) == 0
    assert json.loads((clone / "sweep" / "results.json").read_text())["arms"] == results["arms"]
    for arm in ("ppo", "lr0"):  # no fine-tune ran again: the ledger keeps no checkpoint
        assert not (step_dir(clone / "sweep" / "work", f"ft_{arm}_{TASK}_seed0") / CHECKPOINT).exists()
    # an evaluation still to run reruns its fine-tune (finished only in the ledger) for the checkpoint
    shutil.rmtree(clone / "sweep" / "steps" / f"eval_ft_ppo_{TASK}_seed0")
    shutil.rmtree(step_dir(clone / "sweep" / "work", f"eval_ft_ppo_{TASK}_seed0"))
    assert finetune_sweep.main(fresh) == 0
    assert (step_dir(clone / "sweep" / "work", f"ft_ppo_{TASK}_seed0") / CHECKPOINT).exists()
    assert not (step_dir(clone / "sweep" / "work", f"ft_lr0_{TASK}_seed0") / CHECKPOINT).exists()
    assert len(json.loads((clone / "sweep" / "results.json").read_text())["arms"]["ppo"][TASK]) == 1
