"""What a newcomer meets at the console scripts: one-line errors naming cause and fix, `--help` that opens
with the flags a run needs, and a closing line saying what a command wrote."""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import pytest
from helpers import make_state_dataset, run_cli

from lerobot_sodp.finetune.metrics import read_metrics
from lerobot_sodp.progress import LineProgress

PRESET = (
    "--config_path=policies/sodp_metaworld_state.json"  # run from the repository root, as the README says
)


def last_line(res) -> str:
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    return lines[-1] if lines else ""


def assert_one_line_error(res, *needles: str) -> str:
    assert res.returncode != 0
    assert "Traceback" not in res.stderr, res.stderr[-3000:]
    line = last_line(res)
    assert "error: " in line
    for needle in needles:
        assert needle in line, line
    return line


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return make_state_dataset(
        tmp_path_factory.mktemp("ds") / "ds", n_episodes=3, length=40, repo_id="local/ds"
    )


def test_train_on_a_missing_local_root_names_the_missing_info_json(tmp_path):
    missing = tmp_path / "scripted"
    res = run_cli(
        ["lerobot-sodp-train", "--policy.type=sodp", "--policy.push_to_hub=false",
         "--dataset.repo_id=local/x", f"--dataset.root={missing}", "--policy.device=cpu",
         f"--output_dir={tmp_path / 'O'}"],
        env={"HF_DATASETS_OFFLINE": "1"},
    )  # fmt: skip
    line = assert_one_line_error(res, f"{missing}/meta/info.json not found", "--dataset.root")
    assert line.startswith("lerobot-sodp-train: error:")
    assert "OfflineModeIsEnabled" not in res.stderr and "huggingface.co" not in res.stderr


def test_train_without_preset_says_how_to_keep_the_checkpoint_local(dataset, tmp_path):
    res = run_cli(
        ["lerobot-sodp-train", "--policy.type=sodp", "--dataset.repo_id=local/ds",
         f"--dataset.root={dataset}", "--policy.device=cpu", f"--output_dir={tmp_path / 'O'}"]
    )  # fmt: skip
    assert_one_line_error(res, "--policy.push_to_hub=false", "--policy.repo_id=")
    assert not (tmp_path / "O").exists()


def test_train_logs_its_loss_every_twentieth_and_names_its_checkpoint(dataset, tmp_path):
    out = tmp_path / "O"
    res = run_cli(
        ["lerobot-sodp-train", PRESET, "--dataset.repo_id=local/ds", f"--dataset.root={dataset}",
         "--steps=40", "--batch_size=16", "--num_workers=0", "--policy.device=cpu", f"--output_dir={out}"]
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    loss_lines = [line for line in res.stderr.splitlines() if " loss:" in line]
    assert len(loss_lines) == 20  # the preset's log_freq is 500; 40 steps log every 2
    assert "Training:" not in res.stderr  # no bar redraws in a captured (non-terminal) run
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    assert last_line(res).endswith(f"Wrote 40 training steps to {out}; checkpoint: --policy.path={ckpt}")
    again = run_cli(
        ["lerobot-sodp-train", PRESET, "--dataset.repo_id=local/ds", f"--dataset.root={dataset}",
         "--steps=40", "--policy.device=cpu", f"--output_dir={out}"]
    )  # fmt: skip
    assert_one_line_error(again, "already exists", "--resume=true")


def test_finetune_bad_value_ends_with_our_message_not_draccus(pretrained, tmp_path):
    res = run_cli(
        ["lerobot-sodp-finetune", f"--policy.path={pretrained}", "--env.type=metaworld_state",
         "--finetune.reg=typo", f"--output_dir={tmp_path / 'ft'}"]
    )  # fmt: skip
    line = assert_one_line_error(res, "--finetune.reg must be one of", "'typo'")
    assert line.startswith("lerobot-sodp-finetune: error:")
    assert "Couldn't instantiate" not in res.stderr


def test_finetune_unknown_task_names_the_nearest(pretrained, tmp_path):
    res = run_cli(
        ["lerobot-sodp-finetune", f"--policy.path={pretrained}", "--env.type=metaworld_state",
         "--env.task=reech-v3", f"--output_dir={tmp_path / 'ft'}"]
    )  # fmt: skip
    line = assert_one_line_error(res, "Unknown Meta-World task 'reech-v3'; did you mean 'reach-v3'?")
    assert len(line) < 250 and "button-press" not in line  # no list of all 50 names
    assert not (tmp_path / "ft").exists()


def test_finetune_missing_pretrain_dataset_is_not_a_hub_lookup(pretrained, tmp_path):
    res = run_cli(
        ["lerobot-sodp-finetune", f"--policy.path={pretrained}", "--env.type=metaworld_state",
         "--finetune.reg=pretrain", f"--finetune.pretrain_dataset.root={tmp_path / 'nope'}",
         f"--output_dir={tmp_path / 'ft'}"]
    )  # fmt: skip
    assert_one_line_error(res, "--finetune.pretrain_dataset.root=", "meta/info.json not found")


def test_lerobot_eval_on_our_env_ends_an_unknown_task_in_one_line(pretrained, tmp_path):
    res = run_cli(
        ["lerobot-eval", f"--policy.path={pretrained}", "--env.type=metaworld_state",
         "--env.task=drawer-clos-v3", "--eval.n_episodes=1", "--eval.batch_size=1", "--policy.device=cpu",
         f"--output_dir={tmp_path / 'E'}"]
    )  # fmt: skip
    assert_one_line_error(res, "did you mean 'drawer-close-v3'?")


def test_collect_and_convert_errors(tmp_path):
    res = run_cli(["lerobot-sodp-collect", "--behavior=scriptd", f"--root={tmp_path / 'd'}"])
    assert_one_line_error(res, "--behavior must be one of", "'scriptd'")
    res = run_cli(["lerobot-sodp-collect", "--env.type=adroit", "--env.task=dor", f"--root={tmp_path / 'd'}"])
    assert_one_line_error(res, "did you mean 'door'?")
    res = run_cli(["lerobot-sodp-convert", "--format=flatt", "--input=x", f"--root={tmp_path / 'c'}"])
    assert_one_line_error(res, "--format='flatt' is not one of")


def test_collect_summary_and_an_existing_root(tmp_path):
    root = tmp_path / "scripted"
    args = ["lerobot-sodp-collect", "--behavior=scripted", "--env.task=reach-v3", "--env.episode_length=60",
            "--n_episodes=3", "--repo_id=local/scripted", f"--root={root}"]  # fmt: skip
    res = run_cli(args)
    assert res.returncode == 0, res.stderr[-3000:]
    info = json.loads((root / "meta" / "info.json").read_text())
    line = last_line(res)
    assert "Wrote 3 episodes (" in line and f"{info['total_frames']} frames, 1 task(s) to {root}" in line
    assert f"--dataset.repo_id=local/scripted --dataset.root={root}" in line
    assert "\r" not in res.stderr  # plain progress lines in a captured run
    again = run_cli(args)
    assert_one_line_error(again, f"Output root {root} already exists", "--overwrite=true")


def test_finetune_summary_reads_the_run_folder(pretrained, tmp_path):
    out = tmp_path / "ft"
    res = run_cli(
        ["lerobot-sodp-finetune", f"--policy.path={pretrained}", "--env.type=sodp_toy_target",
         "--env.episode_length=8", "--finetune.n_envs=2", "--finetune.async_envs=false",
         "--finetune.total_env_steps=32", "--finetune.n_init_episodes=2", "--finetune.minibatch_size=8",
         "--finetune.n_eval_episodes=2", "--finetune.final_eval_episodes=4", "--policy.device=cpu",
         f"--output_dir={out}"],
        timeout=300,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    rows = read_metrics(out / "metrics.csv")
    used = int(rows[-1]["env_steps"])  # every env step, the seeding included
    assert int(rows[-1]["eval_episodes"]) == 4  # the final evaluation's own episode count
    rate = float(rows[-1]["eval_success_rate"])
    se = math.sqrt(rate * (1 - rate) / 4)
    assert last_line(res).endswith(
        f"Fine-tuned for {used} env steps (seeding included); final success {100 * rate:.1f}% of 4 episodes "
        f"(standard error {100 * se:.1f} points); checkpoint: "
        f"--policy.path={out / 'checkpoints' / 'last' / 'pretrained_model'}"
    )
    assert int(rows[-1]["seed_env_steps"]) > 0 and "\r" not in res.stderr


@pytest.mark.parametrize(
    ("script", "first_flags"),
    [
        ("lerobot-sodp-finetune", ["--policy.path=", "--env.task=", "--policy.device=",
                                   "--finetune.total_env_steps=", "--output_dir="]),
        ("lerobot-sodp-train", ["--config_path=", "--dataset.root=", "--policy.device=", "--steps=",
                                "--output_dir="]),
        ("lerobot-sodp-collect", ["--behavior=", "--env.task=", "--n_episodes=", "--root="]),
        ("lerobot-sodp-convert", ["--format=", "--input=", "--select=", "--root="]),
    ],
)  # fmt: skip
def test_help_opens_with_the_flags_a_run_needs(script, first_flags):
    res = run_cli([script, "--help"], timeout=120)
    assert res.returncode == 0 and "Traceback" not in res.stderr
    head, _, full = res.stdout.partition("All flags:")
    for flag in first_flags:
        assert f"  {flag}" in head, flag
    assert "usage:" in full and "---- " not in res.stdout
    if script in ("lerobot-sodp-finetune", "lerobot-sodp-collect"):
        assert f"{script} --env.type=metaworld_state --help" in head
    if script in ("lerobot-sodp-finetune", "lerobot-sodp-train"):
        assert f"{script} --policy.type=sodp --help" in head


def test_finetune_help_texts_keep_their_words_without_section_markers():
    res = run_cli(["lerobot-sodp-finetune", "--help"], timeout=120)
    flat = " ".join(res.stdout.split())
    assert "RL fine-tuning of a pre-trained sodp or diffusion policy" in flat  # every type it fine-tunes
    assert "--finetune.n_envs int Parallel training envs per process" in flat
    assert "--finetune.reg str `bc`: L_pre on the target buffer" in flat


def test_line_progress_logs_a_tenth_at_a_time(caplog):
    with caplog.at_level(logging.INFO, logger="lerobot_sodp.progress"):
        bar = LineProgress(total=95, desc="collecting", unit="ep")
        for _ in range(95):
            bar.set_postfix(success="1/2")
            bar.update(1)
        bar.close()
    lines = [r.getMessage() for r in caplog.records]
    assert lines[0] == "collecting: 10/95 ep (success=1/2)"
    assert lines[-1] == "collecting: 95/95 ep (success=1/2)" and len(lines) == 10
