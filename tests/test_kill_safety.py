"""What a SIGKILL at any moment can leave behind, and how the next run reads it (eval/kill_resume.py drives
the real commands; these are the pieces it relies on, in isolation)."""

from lerobot_sodp.finetune.checkpoint import point_last_at, remove_partial_checkpoints
from lerobot_sodp.finetune.metrics import COLUMNS, MetricsLog, read_metrics


def test_last_is_swapped_in_one_rename_and_never_missing(tmp_path):
    for step in ("000010", "000020"):
        (tmp_path / step).mkdir()
    point_last_at(tmp_path / "000010")
    assert (tmp_path / "last").resolve() == (tmp_path / "000010").resolve()
    (tmp_path / ".last.tmp").symlink_to("000010")  # what a kill between symlink and rename leaves
    point_last_at(tmp_path / "000020")
    assert (tmp_path / "last").resolve() == (tmp_path / "000020").resolve()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["000010", "000020", "last"]


def test_partial_checkpoint_folders_are_removed_and_whole_ones_kept(tmp_path):
    (tmp_path / "000010").mkdir()
    (tmp_path / ".000020.tmp" / "pretrained_model").mkdir(parents=True)
    point_last_at(tmp_path / "000010")
    assert [p.name for p in remove_partial_checkpoints(tmp_path)] == [".000020.tmp"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["000010", "last"]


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
    import subprocess

    from lerobot_sodp.data.writing.staging import remove_stale_staging, staging_dir

    dead = subprocess.Popen(["true"])
    dead.wait()
    target = tmp_path / "ds"
    stale = tmp_path / f".ds.tmp-{dead.pid}-0123abcd"
    live = staging_dir(target)  # this process's own
    other = tmp_path / f".ds2.tmp-{dead.pid}-0123abcd"  # another output's staging
    for p in (stale, live, other):
        p.mkdir()
    assert remove_stale_staging(target) == [stale]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([live.name, other.name])


def test_resume_of_a_run_killed_before_its_first_checkpoint_starts_over(tmp_path):
    import pytest
    from lerobot.configs.policies import PreTrainedConfig
    from test_policy import make_config

    from lerobot_sodp.envs.toy_target import ToyTargetEnvConfig
    from lerobot_sodp.finetune.config import FinetunePipelineConfig
    from lerobot_sodp.modeling_sodp import SODPPolicy

    planner = tmp_path / "planner"
    SODPPolicy(make_config()).save_pretrained(planner)
    out = tmp_path / "run"
    MetricsLog(out / "metrics.csv").append({"phase": "pretrained", "iteration": 0, "env_steps": 0})

    def config() -> FinetunePipelineConfig:
        policy = PreTrainedConfig.from_pretrained(planner)
        policy.pretrained_path = planner
        return FinetunePipelineConfig(env=ToyTargetEnvConfig(), policy=policy, output_dir=out, resume=True)

    cfg = config()
    cfg.validate()
    assert cfg.resume is False
    cfg.validate()  # every process validates: the second look accepts the folder too
    assert read_metrics(MetricsLog(out / "metrics.csv").path) == []  # the fresh run's file starts empty
    (out / "checkpoints" / "000100").mkdir(parents=True)  # a checkpoint but no `last`: not ours to guess
    with pytest.raises(FileNotFoundError, match="checkpoints/last does not exist"):
        config().validate()
