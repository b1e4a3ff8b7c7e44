"""`lerobot-sodp-finetune` end to end: checkpoints lerobot-eval loads, CSV, plot, SIGTERM, Hub pull and
push."""

import json
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest
from helpers import VENV_BIN, free_port, run_cli

from lerobot_sodp.finetune import hub
from lerobot_sodp.finetune.config import resolve_policy_path
from lerobot_sodp.finetune.metrics import read_metrics


def _check_run(out: Path) -> list[dict]:
    last = out / "checkpoints" / "last"
    assert last.is_symlink()
    for f in ("config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json"):
        assert (last / "pretrained_model" / f).is_file(), f
    for f in (
        "training_step.json",
        "planner/optimizer_state.safetensors",
        "critic/optimizer_state.safetensors",
        "critic.safetensors",
        "rng_state.safetensors",
        "finetune_state_rank0.pt",
    ):
        assert (last / "training_state" / f).is_file(), f
    assert (out / "learning_curve.png").stat().st_size > 1000
    rows = read_metrics(out / "metrics.csv")
    assert rows and rows[-1]["eval_success_rate"] != ""
    return rows


def _eval(ckpt: Path, out: Path, *extra: str) -> dict:
    res = run_cli(
        [
            "lerobot-eval", f"--policy.path={ckpt}", "--env.type=metaworld_state", "--env.task=reach-v3",
            "--eval.n_episodes=2", "--eval.batch_size=2", "--policy.device=cpu", f"--output_dir={out}",
            *extra,
        ]
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads((out / "eval_info.json").read_text())


@pytest.mark.slow  # 55 s on an idle 2-core machine, 250 s when shared: over the suite budget
def test_short_metaworld_finetune_then_lerobot_eval(pretrained, tmp_path):
    out = tmp_path / "ft"
    res = run_cli(
        [
            "lerobot-sodp-finetune", f"--policy.path={pretrained}", "--env.type=metaworld_state",
            "--env.task=reach-v3", "--env.episode_length=40", "--finetune.n_envs=2",
            "--finetune.total_env_steps=150",
            "--finetune.n_init_episodes=2", "--finetune.n_eval_episodes=2", "--finetune.minibatch_size=8",
            "--policy.device=cpu", f"--output_dir={out}",
        ]
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    rows = _check_run(out)
    assert [r["phase"] for r in rows][:2] == ["pretrained", "seed"] and rows[-1]["phase"] == "train"
    assert int(rows[-1]["env_steps"]) >= 150
    info = _eval(
        out / "checkpoints" / "last" / "pretrained_model", tmp_path / "eval", "--env.episode_length=40"
    )
    assert info["overall"]["n_episodes"] == 2
    # refuses to overwrite the finished run
    again = run_cli(["lerobot-sodp-finetune", f"--policy.path={pretrained}", "--env.type=metaworld_state",
                     "--policy.device=cpu", f"--output_dir={out}"])  # fmt: skip
    assert again.returncode != 0 and "--resume=true" in again.stderr


@pytest.mark.slow
def test_acceptance_cli(pretrained, tmp_path):
    """The literal command at every other default: the 30-step planner never succeeds on reach, so seeding
    runs its whole max_init_episodes budget (40 episodes, 20k env steps) before the 2 fine-tune iterations."""
    out = tmp_path / "O"
    res = run_cli(
        [
            "lerobot-sodp-finetune", f"--policy.path={pretrained}", "--env.type=metaworld_state",
            "--env.task=reach-v3",
            "--finetune.n_envs=2", "--finetune.total_env_steps=2000", "--policy.device=cpu",
            f"--output_dir={out}",
        ],
        timeout=1800,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    _check_run(out)
    _eval(out / "checkpoints" / "last" / "pretrained_model", tmp_path / "E")


def _wait_for(condition, proc: subprocess.Popen, what: str, log: Path, bound_s: float = 900.0) -> None:
    """Poll `condition` until it holds; fail at once if `proc` exits first, or after `bound_s` (generous:
    a loaded 2-core machine takes minutes to import torch and LeRobot and start the run)."""
    deadline = time.monotonic() + bound_s
    while not condition():
        if proc.poll() is not None:
            tail = log.read_text()[-3000:]
            pytest.fail(f"the fine-tuner exited ({proc.returncode}) before {what}:\n{tail}")
        if time.monotonic() > deadline:
            pytest.fail(f"no {what} within {bound_s:.0f} s:\n{log.read_text()[-3000:]}")
        time.sleep(0.2)


def _rows_written(csv: Path) -> int:
    return len(csv.read_text().splitlines()) - 1 if csv.exists() else 0


def test_sigterm_writes_a_final_checkpoint(pretrained, tmp_path):
    out = tmp_path / "ft"
    args = [
        str(VENV_BIN / "lerobot-sodp-finetune"), f"--policy.path={pretrained}", "--env.type=sodp_toy_target",
        "--env.episode_length=8", "--finetune.n_envs=2", "--finetune.async_envs=false",
        "--finetune.total_env_steps=10000000", "--finetune.n_init_episodes=0", "--finetune.save_freq=0",
        "--finetune.eval_freq=-1", "--finetune.minibatch_size=8", "--policy.device=cpu",
        f"--output_dir={out}",
    ]  # fmt: skip
    csv, log = out / "metrics.csv", tmp_path / "stderr.log"
    with open(log, "w") as err_file:  # a file, not a pipe: a child never blocks on a full pipe
        proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=err_file, text=True,
                                env={**os.environ, "HF_HUB_OFFLINE": "1"})  # fmt: skip
        try:
            _wait_for(lambda: _rows_written(csv) >= 2, proc, "2 metrics rows", log)
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=600)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    err = log.read_text()
    assert proc.returncode == 0, err[-3000:]
    assert "signal SIGTERM: writing a final checkpoint" in err
    assert err.count("Checkpoint ") == 1, err[-3000:]  # one final save, wherever the signal landed
    last = out / "checkpoints" / "last"
    assert (last / "pretrained_model" / "model.safetensors").is_file()
    step = json.loads((last / "training_state" / "training_step.json").read_text())["step"]
    rows = read_metrics(out / "metrics.csv")
    assert step == int(rows[-1]["env_steps"])  # the checkpoint is the last logged iteration


def _fake_hub_cache(cache: Path, repo_id: str, folder: Path) -> None:
    """The layout huggingface_hub's snapshot_download leaves behind (models--org--name/snapshots/<rev>)."""
    revision = "0123456789abcdef0123456789abcdef01234567"
    repo = cache / f"models--{repo_id.replace('/', '--')}"
    shutil.copytree(folder, repo / "snapshots" / revision)
    (repo / "refs").mkdir(parents=True)
    (repo / "refs" / "main").write_text(revision)


def test_hub_pull_from_offline_cache_and_push_folder_completeness(pretrained, tmp_path, monkeypatch):
    cache = tmp_path / "hf_cache"
    _fake_hub_cache(cache, "someone/sodp-pretrained", pretrained)
    monkeypatch.setenv("HF_HUB_CACHE", str(cache))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    import huggingface_hub.constants as hf_constants

    monkeypatch.setattr(hf_constants, "HF_HUB_CACHE", str(cache))
    monkeypatch.setattr(hf_constants, "HF_HUB_OFFLINE", True)
    local = resolve_policy_path("someone/sodp-pretrained")
    assert (local / "model.safetensors").is_file() and str(cache) in str(local)
    with pytest.raises(FileNotFoundError, match="neither a local folder nor a Hub model id"):
        resolve_policy_path("someone/not-cached")

    card = hub.model_card(
        "me/sodp-ft", "someone/sodp-pretrained", "metaworld_state", "reach-v3", {"success_rate": 0.5}, "sodp"
    )
    assert "A LeRobot `sodp` policy fine-tuned" in card and "- sodp\n" in card
    # the card names the type fine-tuned
    other = hub.model_card("me/dp-ft", None, "sodp_toy_target", "reach", None, "diffusion")
    assert "A LeRobot `diffusion` policy fine-tuned" in other
    assert "`sodp`" not in other and "- sodp\n" not in other and "- diffusion\n" in other
    staged = hub.stage_push_folder(pretrained, tmp_path / "push", card)
    names = {p.name for p in staged.iterdir()}
    assert set(hub.REQUIRED_FILES) <= names and "README.md" in names
    assert any(n.startswith("policy_preprocessor_step_") and n.endswith(".safetensors") for n in names)
    assert "base_model: someone/sodp-pretrained" in (staged / "README.md").read_text()
    # what would be pushed is a complete policy: LeRobot loads it with its processors
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_sodp.modeling_sodp import SODPPolicy

    policy = SODPPolicy.from_pretrained(staged)
    make_pre_post_processors(policy.config, pretrained_path=str(staged))
    (tmp_path / "incomplete").mkdir()
    with pytest.raises(FileNotFoundError, match="model.safetensors"):
        hub.stage_push_folder(tmp_path / "incomplete", tmp_path / "push2", card)


@pytest.mark.parametrize(
    ("launcher", "task"),
    [
        (["--cpu", "--num_processes=2"], "toy"),
        (["--multi_gpu", "--num_processes=2"], "near@0.5,far@-0.5"),
    ],
    ids=["cpu", "multi_gpu-two_tasks"],
)
def test_two_processes_each_with_their_own_envs(pretrained, tmp_path, launcher, task):
    """The issue's `accelerate launch --num_processes=2 --cpu` (accelerate starts one process; the fine-tuner
    re-runs itself under torch.distributed.run) and accelerate's multi-process launcher, on a CPU machine;
    the second also fine-tunes one planner on two tasks (each process runs one env of each)."""
    out = tmp_path / "ft"
    res = run_cli(
        [
            "accelerate", "launch", *launcher, f"--main_process_port={free_port()}",
            "-m", "lerobot_sodp.scripts.finetune",
            f"--policy.path={pretrained}", "--env.type=sodp_toy_target", "--env.episode_length=8",
            f"--env.task={task}",
            "--finetune.n_envs=2", "--finetune.async_envs=false", "--finetune.total_env_steps=64",
            "--finetune.n_init_episodes=2", "--finetune.minibatch_size=8", "--finetune.n_eval_episodes=2",
            "--policy.device=cpu", f"--output_dir={out}",
        ],
        timeout=240,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    assert "started ONE process" not in res.stderr
    assert "weights identical on 2 processes" in res.stderr + res.stdout  # gradients averaged alike
    state = out / "checkpoints" / "last" / "training_state"
    assert (state / "finetune_state_rank0.pt").is_file() and (state / "finetune_state_rank1.pt").is_file()
    pretrained_row, *rows = read_metrics(out / "metrics.csv")
    assert pretrained_row["phase"] == "pretrained" and pretrained_row["eval_success_rate"] != ""
    # 2 processes x 2 envs x one 8-step episode per seeding iteration
    assert (
        rows[0]["phase"] == "seed" and int(rows[0]["episodes"]) == 4 and int(rows[0]["seed_env_steps"]) == 32
    )
    if "," in task:  # success per task, summed over both processes' envs of that task
        assert all(rows[0][f"success_rate/{t}"] != "" for t in ("near@0.5", "far@-0.5"))
        assert rows[-1]["eval_success_rate/far@-0.5"] != ""
