"""The README walked as a newcomer walks it: every `lerobot-*` command of its bash blocks, verbatim and in
order, from a fresh folder holding only the presets, each reading what an earlier one wrote. Only the
values of the budget flags the README itself shows are made tiny."""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
from pathlib import Path

import pytest
from helpers import REPO_ROOT, VENV_BIN

# Budget flags the README's commands show, and the tiny values the chain runs them with.
TINY = {
    "--n_episodes": "1",
    "--sac.steps": "300",
    "--steps": "20",
    "--batch_size": "16",
    "--eval.n_episodes": "1",
    "--eval.batch_size": "1",
    "--finetune.total_env_steps": "1000",
    "--finetune.n_eval_episodes": "1",
    "--finetune.final_eval_episodes": "1",
}


def readme_commands() -> list[str]:
    """The `lerobot-*` commands of the README's bash blocks, continuation lines joined, in order."""
    text = (REPO_ROOT / "README.md").read_text()
    commands = []
    for block in re.findall(r"```bash\n(.*?)```", text, flags=re.DOTALL):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split(" # ")[0].strip()
            if line.startswith("lerobot-"):
                commands.append(line)
    return commands


def tiny(command: str) -> list[str]:
    args = shlex.split(command)
    out = []
    for arg in args:
        flag, eq, _ = arg.partition("=")
        out.append(f"{flag}={TINY[flag]}" if eq and flag in TINY else arg)
    return out


def test_readme_shows_every_budget_flag_it_needs():
    commands = readme_commands()
    assert commands, "no lerobot-* commands found in the README"
    for command in commands:
        args = shlex.split(command)
        assert args[0] in {p.name for p in VENV_BIN.iterdir()}, f"not an installed command: {command}"
        if args[0] == "lerobot-eval":
            assert any(a.startswith("--eval.n_episodes=") for a in args), command
        if args[0] == "lerobot-sodp-finetune":  # its evaluations are a budget too
            assert any(a.startswith("--finetune.final_eval_episodes=") for a in args), command
        if args[0] == "lerobot-train" and "--policy.type=diffusion" in args:
            # DiffusionConfig's default mapping has no ENV entry: environment_state would go in unnormalised
            flag = "--policy.normalization_mapping="
            (mapping,) = [a.removeprefix(flag) for a in args if a.startswith(flag)]
            assert json.loads(mapping).get("ENV") == "MIN_MAX", command
        if args[0] == "lerobot-sodp-train":
            assert any(a.startswith("--steps=") for a in args), command
            assert any(a.startswith("--output_dir=") for a in args), command
            if not any(a.startswith("--config_path=") for a in args):
                assert "--policy.push_to_hub=false" in args and any(
                    a.startswith("--batch_size=") for a in args
                )


@pytest.mark.slow  # every README command end to end, at tiny budgets: several minutes on 2 cores
def test_readme_commands_run_verbatim_in_order(tmp_path):
    shutil.copytree(REPO_ROOT / "policies", tmp_path / "policies")
    env = {
        **os.environ,
        "PATH": f"{VENV_BIN}{os.pathsep}{os.environ['PATH']}",
        "HF_HUB_OFFLINE": "1",
        "HF_DATASETS_OFFLINE": "1",
        "MUJOCO_GL": "egl",
        "WANDB_MODE": "disabled",
    }
    for command in readme_commands():
        args = tiny(command)
        evals_before = set(tmp_path.rglob("eval_info.json"))
        res = subprocess.run(args, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=1800)
        assert res.returncode == 0, f"{command}\n{res.stderr[-3000:]}"
        assert "Traceback" not in res.stderr, f"{command}\n{res.stderr[-3000:]}"
        assert_wrote_its_outputs(args, tmp_path, evals_before)


def assert_wrote_its_outputs(args: list[str], cwd: Path, evals_before: set[Path]) -> None:
    """What the command says it writes is there: a dataset at --root, a checkpoint (train, fine-tune) or
    files (collect) at --output_dir, a new eval_info.json with scored episodes (lerobot-eval)."""
    flags = dict(a.removeprefix("--").split("=", 1) for a in args[1:] if a.startswith("--") and "=" in a)
    if "root" in flags:
        info = json.loads((cwd / flags["root"] / "meta" / "info.json").read_text())
        assert info["total_episodes"] >= 1 and info["total_frames"] >= 1, args
    if "output_dir" in flags:
        out = cwd / flags["output_dir"]
        if args[0] in ("lerobot-sodp-train", "lerobot-sodp-finetune"):
            assert (out / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").is_file(), args
        if args[0] == "lerobot-train" and "--policy.type=diffusion" in args:
            assert_normalises_environment_state(out / "checkpoints" / "last" / "pretrained_model")
        else:
            assert any(p.is_file() and p.stat().st_size > 0 for p in out.rglob("*")), args
    if args[0] == "lerobot-eval":
        (new,) = set(cwd.rglob("eval_info.json")) - evals_before
        assert json.loads(new.read_text())["overall"]["n_episodes"] >= 1, args


def assert_normalises_environment_state(pretrained: Path) -> None:
    """The trained policy's preprocessor min-max normalises `observation.environment_state` with the
    dataset's stats, as it does `observation.state`."""
    steps = json.loads((pretrained / "policy_preprocessor.json").read_text())["steps"]
    (normalizer,) = [s for s in steps if s.get("registry_name") == "normalizer_processor"]
    assert normalizer["config"]["norm_map"].get("ENV") == "MIN_MAX", pretrained
    assert normalizer["config"]["features"]["observation.environment_state"]["type"] == "ENV", pretrained
