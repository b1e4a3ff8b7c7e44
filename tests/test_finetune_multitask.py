"""One planner fine-tuned on several tasks at once: env-to-task assignment, per-task target buffers,
per-task reward scale and advantages, per-task metrics, and a 2-task checkpoint scored by lerobot-eval."""

import json

import numpy as np
import pytest
import torch
from helpers import assert_same_rows, make_cfg, run_cli

from lerobot_sodp.constants import OBS_STATE
from lerobot_sodp.envs.metaworld_config import MetaworldStateEnvConfig
from lerobot_sodp.finetune.advantages import ReturnScaler, TaskReturnScalers, whiten, whiten_per_task
from lerobot_sodp.finetune.buffers import TargetBuffer, TaskTargetBuffers
from lerobot_sodp.finetune.metrics import read_metrics
from lerobot_sodp.finetune.paths import FINETUNE_CONFIG
from lerobot_sodp.finetune.tasks import assign_tasks, envs_by_task
from lerobot_sodp.finetune.trainer import iterate, train
from lerobot_sodp.scripts.finetune import start_run

TWO_TOY_TASKS = "near@0.5,far@-0.5"


# ---------------------------------------------------------------- pure parts, hand-made numbers
def test_tasks_are_spread_round_robin_over_the_env_workers():
    env_tasks = assign_tasks(["a", "b", "c"], 8)
    assert env_tasks == ["a", "b", "c", "a", "b", "c", "a", "b"]
    assert {t: env_tasks.count(t) for t in "abc"} == {"a": 3, "b": 3, "c": 2}
    # pipelined env groups take contiguous halves: each half still runs every task
    assert set(env_tasks[:4]) == set(env_tasks[4:]) == {"a", "b", "c"}
    assert {t: cols.tolist() for t, cols in envs_by_task(env_tasks).items()} == {
        "a": [0, 3, 6], "b": [1, 4, 7], "c": [2, 5],
    }  # fmt: skip
    with pytest.raises(ValueError, match=r"n_envs=2 must be >= the number of tasks \(3"):
        assign_tasks(["a", "b", "c"], 2)


def _episode(value: float, n: int = 2) -> tuple[dict, torch.Tensor]:
    return {OBS_STATE: torch.full((n, 2, 3), value)}, torch.full((n, 4, 2), value)


def test_per_task_target_buffers_keep_a_hard_tasks_successes_and_sample_tasks_evenly():
    buffers = TaskTargetBuffers(["easy", "hard", "never"], 4, {OBS_STATE: (2, 3)}, (4, 2))
    buffers.add_episode("hard", *_episode(-1.0))
    for i in range(10):  # many more easy successes than one task's capacity
        buffers.add_episode("easy", *_episode(float(i + 1)))
    assert buffers.sizes() == {"easy": 4, "hard": 2, "never": 0}
    assert len(buffers) == 6 and buffers.n_episodes_added == 11
    # FIFO within a task: the easy buffer holds its last two episodes, the hard one is untouched
    assert sorted(buffers.buffers["easy"].chunks[:, 0, 0].tolist()) == [9.0, 9.0, 10.0, 10.0]
    obs, chunks = buffers.sample(10, torch.Generator().manual_seed(0))
    tags = chunks[:, 0, 0]
    assert obs[OBS_STATE].shape == (10, 2, 3) and chunks.shape == (10, 4, 2)
    assert int((tags < 0).sum()) == 5 and int((tags > 0).sum()) == 5  # even over the tasks that have any
    odd = buffers.sample(7, torch.Generator().manual_seed(1))[1][:, 0, 0]
    assert sorted([int((odd < 0).sum()), int((odd > 0).sum())]) == [3, 4]
    with pytest.raises(KeyError, match="no target buffer for task 'other'"):
        buffers.add_episode("other", *_episode(0.0))


def test_per_task_target_buffers_round_trip_and_read_a_one_task_checkpoint():
    buffers = TaskTargetBuffers(["a", "b"], 4, {OBS_STATE: (2, 3)}, (4, 2))
    buffers.add_episode("a", *_episode(1.0))
    buffers.add_episode("b", *_episode(2.0, n=3))
    clone = TaskTargetBuffers(["a", "b"], 4, {OBS_STATE: (2, 3)}, (4, 2))
    clone.load_state_dict(buffers.state_dict())
    assert clone.sizes() == {"a": 2, "b": 3}
    assert torch.equal(clone.buffers["b"].chunks, buffers.buffers["b"].chunks)
    with pytest.raises(ValueError, match=r"of tasks \['a', 'b'\], this run's \['a', 'c'\]"):
        TaskTargetBuffers(["a", "c"], 4, {OBS_STATE: (2, 3)}, (4, 2)).load_state_dict(buffers.state_dict())
    old = TargetBuffer(4, {OBS_STATE: (2, 3)}, (4, 2))  # the one-task state of an earlier version
    old.add_episode(*_episode(5.0))
    single = TaskTargetBuffers(["only"], 4, {OBS_STATE: (2, 3)}, (4, 2))
    single.load_state_dict(old.state_dict())
    assert single.sizes() == {"only": 2}
    with pytest.raises(ValueError, match="one-task target buffer"):
        buffers.load_state_dict(old.state_dict())


def test_advantages_are_standardised_within_each_task():
    gen = torch.Generator().manual_seed(0)
    env_tasks = ["big", "small", "big", "small"]
    columns = envs_by_task(env_tasks)
    x = torch.randn(6, 4, generator=gen)
    x[:, [0, 2]] = 100.0 + 10.0 * x[:, [0, 2]]  # one task's advantages are ~100 times the other's
    out = whiten_per_task(x, columns)
    for cols in columns.values():
        assert float(out[:, cols].mean()) == pytest.approx(0.0, abs=1e-5)
        assert float(out[:, cols].std()) == pytest.approx(1.0, abs=1e-4)
    # a shared standardisation would give every step of the small task the same sign
    assert bool((whiten(x)[:, [1, 3]] < 0).all()) and not bool((out[:, [1, 3]] < 0).all())
    # one task: exactly the single-task standardisation
    assert torch.allclose(whiten_per_task(x, envs_by_task(["t"] * 4)), whiten(x))


def test_each_task_gets_its_own_running_reward_scale():
    env_tasks = ["big", "small"]
    columns = envs_by_task(env_tasks)
    rewards = torch.tensor([[10.0, 0.1], [20.0, 0.2], [30.0, 0.1], [10.0, 0.3]])
    ends = torch.tensor([[False, False], [True, True], [False, False], [True, True]])
    scalers = TaskReturnScalers(env_tasks, gamma=0.9)
    scaled = scalers.update_and_scale(rewards, ends, columns)
    for t, col in (("big", 0), ("small", 1)):
        alone = ReturnScaler(0.9)
        alone.update(rewards[:, [col]], ends[:, [col]])
        assert scalers.scalers[t].std == pytest.approx(alone.std)
        assert torch.allclose(scaled[:, col], rewards[:, col] / alone.std)
    assert scalers.scalers["big"].std > 50 * scalers.scalers["small"].std
    # each task's scaled rewards end up on a comparable scale
    assert float(scaled[:, 0].abs().mean()) / float(scaled[:, 1].abs().mean()) < 3
    one = TaskReturnScalers(["t"], gamma=0.9)
    one.load_state_dict(alone.state_dict())  # reads a one-task checkpoint of an earlier version
    assert one.std == pytest.approx(alone.std)


# ---------------------------------------------------------------- the trainer on two toy tasks
def test_two_task_finetune_runs_each_task_on_its_envs_and_logs_per_task(pretrained, tmp_path):
    cfg = make_cfg(
        pretrained,
        tmp_path / "run",
        reg="bc",
        n_envs=4,
        total_env_steps=96,  # 64 of seeding (4 episodes per task on 4 envs), then fine-tuning
        n_init_episodes=4,
        eval_freq=1,
        n_eval_episodes=2,
        env_kwargs={"task": TWO_TOY_TASKS, "success_distance": 1.2},
    )
    trainer = start_run(cfg)
    try:
        assert trainer.env_tasks == ["near@0.5", "far@-0.5", "near@0.5", "far@-0.5"]
        (group,) = trainer.train_env.groups  # sync envs: the env objects are here
        vec = group.vec
        targets = [float(env.unwrapped.target[0]) for env in vec.envs]
        assert targets == [0.5, -0.5, 0.5, -0.5]
        train(trainer)
        sizes = trainer.target.sizes()
        assert set(sizes) == {"near@0.5", "far@-0.5"} and all(n > 0 for n in sizes.values())
        # evaluation: n_envs // n_tasks = 2 envs per task (n_eval_episodes=2), the tasks interleaved
        assert trainer.eval_env_tasks == ["near@0.5", "far@-0.5", "near@0.5", "far@-0.5"]
    finally:
        trainer.close()
    rows = read_metrics(tmp_path / "run" / "metrics.csv")
    train_rows = [r for r in rows if r["phase"] == "train"]
    assert train_rows
    for r in train_rows:
        assert r["success_rate/near@0.5"] != "" and r["success_rate/far@-0.5"] != ""
        assert int(r["target_buffer_size/near@0.5"]) + int(r["target_buffer_size/far@-0.5"]) == int(
            r["target_buffer_size"]
        )
        rates = [float(r[f"eval_success_rate/{t}"]) for t in ("near@0.5", "far@-0.5")]
        assert float(r["eval_success_rate"]) == pytest.approx(np.mean(rates))
    assert (tmp_path / "run" / "learning_curve.png").stat().st_size > 1000


def test_two_task_resume_restores_the_per_task_state(pretrained, tmp_path):
    common = dict(
        reg="bc",
        n_envs=4,
        n_init_episodes=4,
        save_freq=1,
        env_kwargs={"task": TWO_TOY_TASKS, "success_distance": 1.2},
    )
    # two seeding iterations, then three of fine-tuning: the resumed run has two of its own after the first
    full = start_run(make_cfg(pretrained, tmp_path / "full", total_env_steps=160, **common))
    try:
        train(full)
    finally:
        full.close()
    rows = read_metrics(tmp_path / "full" / "metrics.csv")
    stop_at = int([r for r in rows if r["phase"] == "train"][0]["env_steps"])
    assert [r["phase"] for r in rows].count("train") == 3 and int(rows[-1]["env_steps"]) > stop_at
    part = start_run(make_cfg(pretrained, tmp_path / "part", total_env_steps=stop_at, **common))
    try:
        train(part)
        sizes = part.target.sizes()
        stds = {t: s.std for t, s in part.return_scaler.scalers.items()}
    finally:
        part.close()
    resumed = start_run(make_cfg(pretrained, tmp_path / "part", total_env_steps=160, resume=True, **common))
    try:
        assert resumed.target.sizes() == sizes
        assert {t: s.std for t, s in resumed.return_scaler.scalers.items()} == stds
        train(resumed)
    finally:
        resumed.close()
    rows_b = read_metrics(tmp_path / "part" / "metrics.csv")
    assert [r["iteration"] for r in rows_b] == [r["iteration"] for r in rows]
    assert {"success_rate/near@0.5", "target_buffer_size/far@-0.5"} <= rows[-1].keys()
    assert_same_rows(rows, rows_b)  # every column, the per-task ones included


def test_seeding_counts_episodes_per_task_and_waits_for_every_tasks_first_success(pretrained, tmp_path):
    """Task `never` has its target outside the action range: its buffer stays empty, so seeding runs on to
    max_init_episodes per task (2 tasks x 4 = 8 episodes, 2 per iteration), then fine-tuning starts."""
    cfg = make_cfg(
        pretrained,
        tmp_path / "run",
        reg="bc",
        n_envs=2,
        n_init_episodes=2,
        max_init_episodes=4,
        env_kwargs={"task": "near@0.5,never@50", "success_distance": 1.2},
    )
    trainer = start_run(cfg)
    try:
        phases = [iterate(trainer)["phase"] for _ in range(5)]
        assert phases == ["seed", "seed", "seed", "seed", "train"]
        assert trainer.counters.local_seed_episodes == 8
        assert trainer.target.sizes()["never@50"] == 0 and trainer.target.sizes()["near@0.5"] > 0
    finally:
        trainer.close()


def test_multi_task_config_is_refused_when_a_task_would_get_no_env(pretrained, tmp_path):
    cfg = make_cfg(pretrained, tmp_path / "run", n_envs=1, env_kwargs={"task": TWO_TOY_TASKS})
    with pytest.raises(ValueError, match=r"n_envs=1 must be >= the number of tasks \(2"):
        cfg.validate()
    cfg = make_cfg(pretrained, tmp_path / "run", n_envs=4, env_kwargs={"task": "a,a"})
    with pytest.raises(ValueError, match="more than once"):
        cfg.validate()


# ---------------------------------------------------------------- Meta-World: one checkpoint, two tasks
def test_two_task_metaworld_checkpoint_is_scored_on_both_tasks_by_lerobot_eval(pretrained, tmp_path):
    cfg = make_cfg(pretrained, tmp_path / "ft", n_envs=2, total_env_steps=60, eval_freq=-1)
    cfg.env = MetaworldStateEnvConfig(task="reach-v3,drawer-close-v3", episode_length=30)
    trainer = start_run(cfg)
    try:
        assert trainer.env_tasks == ["reach-v3", "drawer-close-v3"]
        (group,) = trainer.train_env.groups
        vec = group.vec
        assert [env.unwrapped.task for env in vec.envs] == ["reach-v3", "drawer-close-v3"]
        ckpt = train(trainer)
    finally:
        trainer.close()
    res = run_cli(
        [
            "lerobot-eval", f"--policy.path={ckpt / 'pretrained_model'}", "--env.type=metaworld_state",
            "--env.task=reach-v3,drawer-close-v3", "--env.episode_length=30", "--env.render_frames=false",
            "--eval.n_episodes=1", "--eval.batch_size=1", "--policy.device=cpu",
            f"--output_dir={tmp_path / 'eval'}",
        ]
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert set(info["per_group"]) == {"reach-v3", "drawer-close-v3"}
    assert all(g["n_episodes"] == 1 for g in info["per_group"].values())
    saved = json.loads((ckpt / "pretrained_model" / FINETUNE_CONFIG).read_text())
    assert saved["env"]["task"] == "reach-v3,drawer-close-v3"
