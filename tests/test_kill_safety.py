"""What a SIGKILL at any moment can leave behind, and how the next run reads it (eval/kill_resume.py drives
the real commands; these are the pieces it relies on, in isolation)."""

import json
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from lerobot_sodp.data.writing.staging import remove_stale_staging_in, staging_dir
from lerobot_sodp.finetune.checkpoint import (
    check_start,
    config_record,
    point_last_at,
    save_checkpoint,
    save_config,
)
from lerobot_sodp.finetune.metrics import COLUMNS, MetricsLog, read_metrics


def dead_pid() -> int:
    """A pid no process has (what a SIGKILLed writer's staging names): the kernel hands out pids below
    pid_max, so unlike the pid of an exited child it cannot be reused by a process started meanwhile."""
    return int(Path("/proc/sys/kernel/pid_max").read_text())


def test_last_is_swapped_in_one_rename_and_never_missing(tmp_path):
    for step in ("000010", "000020"):
        (tmp_path / step).mkdir()
    point_last_at(tmp_path / "000010")
    assert (tmp_path / "last").resolve() == (tmp_path / "000010").resolve()
    (tmp_path / ".last.tmp").symlink_to("000010")  # what a kill between symlink and rename leaves
    point_last_at(tmp_path / "000020")
    assert (tmp_path / "last").resolve() == (tmp_path / "000020").resolve()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["000010", "000020", "last"]


def test_killed_saves_of_any_step_are_removed_and_whole_ones_kept(tmp_path):
    (tmp_path / "000010").mkdir()
    point_last_at(tmp_path / "000010")
    (tmp_path / ".last.tmp").symlink_to("000010")  # point_last_at's own leftover, handled there
    killed = tmp_path / f".000020.tmp-{dead_pid()}-0123abcd"
    (killed / "pretrained_model").mkdir(parents=True)
    live = staging_dir(tmp_path / "000030")  # a save in progress in this process
    live.mkdir()
    assert remove_stale_staging_in(tmp_path) == [killed]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([".last.tmp", live.name, "000010", "last"])


@dataclass
class _Cfg:
    seed: int = 0


class _Processor:
    """A processor pipeline's save_pretrained, writing one file (or failing, as a full disk would)."""

    def __init__(self, name: str, fail: bool = False) -> None:
        self.name, self.fail = name, fail

    def save_pretrained(self, path: Path) -> None:
        if self.fail:
            raise OSError(28, "No space left on device")
        (Path(path) / f"{self.name}.json").write_text("{}")


def test_save_checkpoint_stages_renames_and_never_replaces_a_saved_step(tmp_path):
    import torch
    from helpers import make_config

    from lerobot_sodp.modeling_sodp import SODPPolicy

    policy = SODPPolicy(make_config())
    critic = torch.nn.Linear(3, 1)
    parts = dict(
        policy=policy,
        postprocessor=_Processor("post"),
        cfg=_Cfg(),
        optimizers={"planner": torch.optim.Adam(policy.parameters())},
        frozen=torch.nn.Linear(3, 3),
        critic=critic,
        rank_states=[{"rank": 0}],
    )
    checkpoints = tmp_path / "checkpoints"
    killed = checkpoints / f".000050.tmp-{dead_pid()}-0123abcd"  # a kill inside an earlier save
    killed.mkdir(parents=True)
    first = save_checkpoint(tmp_path, 100, 300, preprocessor=_Processor("pre"), **parts)
    assert sorted(p.name for p in checkpoints.iterdir()) == ["000100", "last"]
    assert (checkpoints / "last").resolve() == first.resolve()
    state = first / "training_state"
    assert (first / "pretrained_model" / "model.safetensors").is_file()
    assert {"critic.safetensors", "frozen_model.safetensors", "finetune_state_rank0.pt"} <= {
        p.name for p in state.iterdir()
    }
    (first / "pretrained_model" / "marker").write_text("kept")
    assert save_checkpoint(tmp_path, 100, 300, preprocessor=_Processor("pre"), **parts) == first
    assert (first / "pretrained_model" / "marker").read_text() == "kept"  # the saved step is not rewritten
    with pytest.raises(OSError, match="No space left"):
        save_checkpoint(tmp_path, 200, 300, preprocessor=_Processor("pre", fail=True), **parts)
    assert sorted(p.name for p in checkpoints.iterdir()) == ["000100", "last"]  # no staging left behind
    assert (checkpoints / "last").resolve() == first.resolve()
    with torch.no_grad():
        critic.weight[0, 0] = float("nan")
    with pytest.raises(RuntimeError, match="critic weight 'weight' holds NaN"):
        save_checkpoint(tmp_path, 200, 300, preprocessor=_Processor("pre"), **parts)
    assert sorted(p.name for p in checkpoints.iterdir()) == ["000100", "last"]


def test_resume_drops_an_unfinished_last_metrics_line(tmp_path):
    path = tmp_path / "metrics.csv"
    log = MetricsLog(path)
    for it in (1, 2, 3):
        log.append({"phase": "train", "iteration": it, "env_steps": 100 * it})
    with open(path, "a") as f:
        f.write("1")  # a kill while row 12 was being written: its first digit
    assert [r["iteration"] for r in read_metrics(path)][-1] == "1"  # read as is, it is a row of iteration 1
    MetricsLog(path, resume_iteration=2)
    rows = read_metrics(path)
    assert [r["iteration"] for r in rows] == ["1", "2"]
    assert tuple(rows[0]) == tuple(COLUMNS)


def test_stale_staging_of_a_dead_writer_is_removed_and_a_live_ones_kept(tmp_path):
    from lerobot_sodp.data.writing.staging import remove_stale_staging

    target = tmp_path / "ds"
    stale = tmp_path / f".ds.tmp-{dead_pid()}-0123abcd"
    live = staging_dir(target)  # this process's own
    other = tmp_path / f".ds2.tmp-{dead_pid()}-0123abcd"  # another output's staging
    for p in (stale, live, other):
        p.mkdir()
    assert remove_stale_staging(target) == [stale]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([live.name, other.name])


def test_resume_of_a_run_killed_before_its_first_checkpoint_starts_over(tmp_path):
    from helpers import make_config
    from lerobot.configs.policies import PreTrainedConfig

    from lerobot_sodp.envs.toy_target import ToyTargetEnvConfig
    from lerobot_sodp.finetune.config import FinetunePipelineConfig
    from lerobot_sodp.modeling_sodp import SODPPolicy

    planner = tmp_path / "planner"
    SODPPolicy(make_config()).save_pretrained(planner)
    out = tmp_path / "run"

    def config() -> FinetunePipelineConfig:
        policy = PreTrainedConfig.from_pretrained(planner)
        policy.pretrained_path = planner
        return FinetunePipelineConfig(env=ToyTargetEnvConfig(), policy=policy, output_dir=out, resume=True)

    # killed during start-up, before its output folder existed (found by eval/kill_resume.py), or while empty
    for state in ("missing", "empty"):
        if state == "empty":
            out.mkdir()
        assert check_start(config()) is None, state  # nothing to resume: the run starts from the planner
    MetricsLog(out / "metrics.csv").append({"phase": "pretrained", "iteration": 0, "env_steps": 0})
    assert check_start(config()) is None
    assert check_start(config()) is None  # every process judges the folder: the second look agrees
    assert read_metrics(MetricsLog(out / "metrics.csv").path) == []  # the fresh run's file starts empty
    (out / "checkpoints" / "000100").mkdir(parents=True)  # a checkpoint but no `last`: not ours to guess
    with pytest.raises(FileNotFoundError, match="checkpoints/last does not exist"):
        check_start(config())
    # without --resume=true a folder that holds anything is never written into
    fresh = config()
    fresh.resume = False
    with pytest.raises(FileExistsError, match=r"--output_dir=.*run exists and is not empty; pass --resume"):
        check_start(fresh)


@dataclass
class _Encodable:
    steps: int = 3
    root: Path = Path("data")


@dataclass
class _NotJsonAfterEncoding:
    steps: int = 3
    blob: bytes = field(default=b"\x00raw")


def test_config_record_is_draccus_encoding_and_falls_back_when_json_cannot_hold_it(tmp_path):
    """A config whose draccus encoding is not JSON (bytes) still gets a config.json, never a crash at save."""
    assert config_record(_Encodable()) == {"steps": 3, "root": "data"}
    save_config(_NotJsonAfterEncoding(), tmp_path / "config.json")
    assert json.loads((tmp_path / "config.json").read_text()) == {"steps": 3, "blob": "b'\\x00raw'"}
