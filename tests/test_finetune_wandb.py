"""`--wandb.enable=true`: a fine-tune's metrics, evaluation videos and checkpoints reach wandb through
LeRobot's own logger (offline mode: the run's records are read back from its .wandb file)."""

import time
from pathlib import Path

import pytest
import torch
from helpers import make_cfg
from lerobot.configs.default import WandBConfig

from lerobot_sodp.finetune.metrics import read_metrics
from lerobot_sodp.finetune.trainer import train
from lerobot_sodp.scripts.finetune import start_run


def _scan(path: Path) -> dict[str, list] | None:
    """The history rows ({key: value}), the artifact names and the record kinds of an offline wandb run's
    .wandb file; None while its last block is still being written."""
    from wandb.proto import wandb_internal_pb2 as pb
    from wandb.sdk.internal import datastore

    store = datastore.DataStore()
    store.open_for_scan(str(path))
    out: dict[str, list] = {"history": [], "artifacts": [], "kinds": []}
    try:
        while (data := store.scan_data()) is not None:
            record = pb.Record()
            record.ParseFromString(data)
            kind = record.WhichOneof("record_type")
            out["kinds"].append(kind)
            if kind == "history":
                items = record.history.item  # a media value is nested: ("eval/video", "path"), ...
                out["history"].append({i.key or ".".join(i.nested_key): i.value_json for i in items})
            elif kind == "artifact":
                out["artifacts"].append(record.artifact.name)
    except AssertionError:  # a record cut off by the end of the file: the writer is not done
        return None
    finally:
        store.close()
    return out


def _records(run_dir: Path, bound_s: float = 600.0) -> dict[str, list]:
    """The run's records once its exit record is on disk. wandb-core keeps the current 32 KiB block of the
    .wandb file in memory until the block is full or the run's stream closes, which can come after
    `wandb.finish()` has returned: until then the file can end anywhere, even right after its header."""
    (path,) = run_dir.glob("run-*.wandb")
    deadline = time.monotonic() + bound_s
    while (records := _scan(path)) is None or "exit" not in records["kinds"]:
        if time.monotonic() > deadline:
            pytest.fail(f"no exit record in {path} within {bound_s:.0f} s of wandb.finish(): {records}")
        time.sleep(0.1)
    assert records["kinds"][-1] == "exit"  # nothing after the exit record: the run was read whole
    return records


def test_wandb_gets_every_metrics_column_the_eval_video_and_the_checkpoint(pretrained, tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "offline")
    cfg = make_cfg(pretrained, tmp_path / "run", total_env_steps=64, eval_freq=1, n_eval_episodes=2)
    cfg.wandb = WandBConfig(enable=True, project="sodp-test", mode="offline")
    run = start_run(cfg)
    try:
        checkpoint = train(run)
    finally:
        run.close()
    rows = read_metrics(tmp_path / "run" / "metrics.csv")
    (run_dir,) = (tmp_path / "run" / "wandb").glob("offline-run-*")
    records = _records(run_dir)
    for row in rows:  # every filled column of every row, under train/ or eval/, at its env step
        step = str(int(float(row["env_steps"])))
        at_step = {k: v for r in records["history"] if r.get("_step") == step for k, v in r.items()}
        for column, value in row.items():
            if value in ("", "nan"):
                continue
            key = f"eval/{column.removeprefix('eval_')}" if column.startswith("eval_") else f"train/{column}"
            assert key in at_step, (key, step)
            if column != "phase":
                assert float(at_step[key]) == pytest.approx(float(value), rel=1e-5), (key, step)
    evaluated = [str(int(float(r["env_steps"]))) for r in rows if r["eval_success_rate"] != ""]
    filmed = [r["_step"] for r in records["history"] if "eval/video.path" in r]
    assert filmed == evaluated and len(evaluated) == 3  # the pre-trained planner's and two more
    videos = sorted((tmp_path / "run" / "eval_videos").glob("*.mp4"))
    assert len(videos) == len(evaluated) and all(v.stat().st_size > 0 for v in videos)
    assert len(records["artifacts"]) == 1 and checkpoint.name in records["artifacts"][0]


def test_wandb_stays_off_unless_enabled(pretrained, tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "offline")
    cfg = make_cfg(pretrained, tmp_path / "run", total_env_steps=16, eval_freq=1, n_eval_episodes=1)
    run = start_run(cfg)
    try:
        train(run)
    finally:
        run.close()
    assert not (tmp_path / "run" / "wandb").exists() and not (tmp_path / "run" / "eval_videos").exists()


def test_the_filmed_episode_is_a_whole_episode_played_as_the_evaluations_play(pretrained, tmp_path):
    """`film_episode` renders the reset and every env step of one episode (the episode length + 1 frames
    when it runs to its time limit), through the evaluations' episode loop, and leaves the global RNG
    alone, so a run with wandb on computes what it computes with wandb off."""
    from lerobot_sodp.finetune.evaluation import eval_seed
    from lerobot_sodp.finetune.wandb_log import film_episode
    from lerobot_sodp.scripts.finetune import start_run

    cfg = make_cfg(pretrained, tmp_path / "run", env_kwargs={"success_distance": 0.0})
    run = start_run(cfg)
    try:
        rng = torch.random.get_rng_state()
        args = (run.env_cfg, run.tasks[0], run.policy, run.adapter, run.postprocessor, eval_seed(cfg.seed))
        frames = film_episode(*args)
        assert torch.equal(torch.random.get_rng_state(), rng)
    finally:
        run.close()
    assert len(frames) == 8 + 1 and frames[0].shape == (8, 8, 3)  # the toy env's frames
