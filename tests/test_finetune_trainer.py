"""The fine-tune trainer on the toy target env (seconds per run) from a real lerobot-train checkpoint."""

import math
import os
from pathlib import Path

import pytest
import torch
from helpers import make_state_dataset, run_cli, sodp_train_args
from lerobot.configs.policies import PreTrainedConfig

from lerobot_sodp.finetune.buffers import episode_segments
from lerobot_sodp.finetune.config import FinetuneConfig, FinetunePipelineConfig, PretrainDatasetConfig
from lerobot_sodp.finetune.metrics import read_metrics
from lerobot_sodp.finetune.toy_env import ToyTargetEnvConfig
from lerobot_sodp.finetune.trainer import Finetuner


def build_pretrained_checkpoint(base: Path) -> Path:
    """A 30-step lerobot-train SODP checkpoint (39-d state, 4-d action), built once per test session."""
    ckpt = base / "pretrain" / "checkpoints" / "last" / "pretrained_model"
    if not ckpt.exists():
        data = base / "pretrain_data"
        if not data.exists():
            make_state_dataset(data, repo_id="local/ft")
        out = run_cli(sodp_train_args("local/ft", data, base / "pretrain"))
        assert out.returncode == 0, out.stderr[-3000:]
    return ckpt


@pytest.fixture(scope="session")
def pretrained(tmp_path_factory) -> Path:
    return build_pretrained_checkpoint(tmp_path_factory.getbasetemp())


def make_cfg(
    ckpt: Path, out: Path, resume: bool = False, env_kwargs: dict | None = None, **ft
) -> FinetunePipelineConfig:
    policy = PreTrainedConfig.from_pretrained(ckpt, cli_overrides=["--device=cpu"])
    policy.pretrained_path = ckpt
    defaults = dict(
        n_envs=4,
        async_envs=False,
        total_env_steps=10_000,
        n_init_episodes=0,
        minibatch_size=16,
        update_epochs=2,
        eval_freq=-1,
        save_freq=0,
        lr=1e-4,
        torch_threads=1,
    )
    env = ToyTargetEnvConfig(**{"episode_length": 8, **(env_kwargs or {})})
    return FinetunePipelineConfig(
        env=env,
        policy=policy,
        finetune=FinetuneConfig(**{**defaults, **ft}),
        output_dir=out,
        seed=7,
        resume=resume,
    )


def _grads(trainer: Finetuner, loss: torch.Tensor) -> torch.Tensor:
    trainer.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    return torch.cat(
        [
            (p.grad if p.grad is not None else torch.zeros_like(p)).flatten()
            for p in trainer.policy.model.parameters()
        ]
    )


def test_toy_env_mean_reward_rises_with_bc(pretrained, tmp_path):
    cfg = make_cfg(
        pretrained, tmp_path / "run", reg="bc", n_envs=8, n_steps=4, lr=3e-4, clip_eps=0.2, update_epochs=4,
        n_init_episodes=8, env_kwargs={"episode_length": 16, "success_distance": 0.6},
    )  # fmt: skip
    trainer = Finetuner(cfg)
    try:
        rows = [trainer.iterate() for _ in range(9)]
    finally:
        trainer.close()
    train = [r["mean_chunk_reward"] for r in rows if r["phase"] == "train"]
    assert rows[0]["phase"] == "seed" and len(train) >= 6
    first, last = sum(train[:2]) / 2, sum(train[-2:]) / 2
    assert last > first + 0.3, f"mean chunk reward did not rise: {train}"


def test_seeding_keeps_only_successful_episodes_and_counts_apart(pretrained, tmp_path):
    cfg = make_cfg(
        pretrained,
        tmp_path / "run",
        reg="bc",
        n_init_episodes=6,
        n_envs=8,
        env_kwargs={"success_distance": 0.5},
    )
    trainer = Finetuner(cfg)
    try:
        row = trainer.iterate()
        segs = episode_segments(trainer.storage.dones, trainer.storage.chunk_success)
        expected = sum(stop - start for _, start, stop, success, _ in segs if success)
        assert row["phase"] == "seed" and row["env_steps"] == 0 and row["seed_env_steps"] > 0
        assert any(s[3] for s in segs) and not all(s[3] for s in segs), "need a mix of outcomes"
        assert len(trainer.target) == expected
        while trainer._seeding():
            trainer.iterate()
        assert trainer.seed_episodes >= 6
        assert trainer.iterate()["phase"] == "train"
    finally:
        trainer.close()


def test_nan_loss_skips_the_update_and_never_reaches_a_checkpoint(pretrained, tmp_path):
    trainer = Finetuner(make_cfg(pretrained, tmp_path / "run", reg="none"))
    try:
        trainer.rollout()
        before = [p.detach().clone() for p in trainer.policy.model.parameters()]
        adv = torch.full_like(trainer.storage.rewards, float("nan"))
        stats = trainer.update(trainer.storage, adv)
        assert stats["updates"] == 0 and stats["skipped_updates"] > 0
        assert all(torch.equal(a, b) for a, b in zip(before, trainer.policy.model.parameters()))
        path = trainer.save()
        from safetensors.torch import load_file

        weights = load_file(path / "pretrained_model" / "model.safetensors")
        assert all(torch.isfinite(w).all() for w in weights.values() if w.is_floating_point())
        # a poisoned weight is refused outright
        with torch.no_grad():
            next(trainer.policy.model.parameters()).view(-1)[0] = float("nan")
        with pytest.raises(RuntimeError, match="NaN"):
            trainer.save()
    finally:
        trainer.close()


@pytest.mark.parametrize("reg", ["bc", "kl", "pretrain"])
def test_each_regulariser_changes_the_gradient(pretrained, tmp_path, reg):
    extra = {}
    if reg == "pretrain":
        extra["pretrain_dataset"] = PretrainDatasetConfig(
            repo_id="local/ft", root=str(pretrained.parents[3] / "pretrain_data")
        )
    trainer = Finetuner(make_cfg(pretrained, tmp_path / "run", reg=reg, **extra))
    try:
        assert trainer.regulariser.__self__ is trainer
        trainer.rollout()
        st = trainer.storage
        if reg == "bc":
            trainer.target.add_episode({k: v[:, 0] for k, v in st.obs.items()}, st.chains[:, 0, -1])
        if reg == "kl":  # at the start the fine-tuned copy equals the reference: drift it first
            with torch.no_grad():
                for p in trainer.policy.model.parameters():
                    p.add_(0.05 * torch.randn_like(p))
        obs = {k: v[:, 0] for k, v in st.obs.items()}
        chains = st.chains[:, 0]
        adv = torch.randn(chains.shape[0])

        def ppo():
            return (
                -adv.unsqueeze(1) * (trainer.chain.log_probs(obs, chains) - st.log_probs[:, 0]).exp()
            ).mean()

        g_none = _grads(trainer, ppo())
        reg_loss = trainer.regulariser(obs, chains)
        assert reg_loss is not None and math.isfinite(reg_loss.item()) and reg_loss.item() > 0
        g_reg = _grads(trainer, ppo() + reg_loss)
        assert not torch.allclose(g_none, g_reg, atol=1e-7)
    finally:
        trainer.close()
    none = Finetuner(make_cfg(pretrained, tmp_path / "none", reg="none"))
    try:
        assert none.regulariser({}, torch.zeros(1)) is None
    finally:
        none.close()


def test_bc_only_objective_has_no_ppo_term(pretrained, tmp_path):
    trainer = Finetuner(make_cfg(pretrained, tmp_path / "run", objective="bc_only", reg="bc",
                                 n_init_episodes=4, env_kwargs={"success_distance": 1.5}))  # fmt: skip
    try:
        while trainer._seeding():
            trainer.iterate()
        assert len(trainer.target) > 0
        before = [p.detach().clone() for p in trainer.policy.model.parameters()]
        row = trainer.iterate()
        assert "loss_ppo" not in row and row["loss_reg"] > 0 and row["updates"] > 0
        assert not all(torch.equal(a, b) for a, b in zip(before, trainer.policy.model.parameters()))
        # EMA (used by inference, evaluation and checkpoints) follows the fine-tuned weights
        for a, b in zip(trainer.policy.model.parameters(), trainer.policy.ema_model.parameters()):
            assert torch.equal(a, b)
    finally:
        trainer.close()


def _comparable(row: dict) -> dict:
    return {k: v for k, v in row.items() if k not in ("env_steps_per_s",) and v != ""}


def test_resume_gives_the_same_metrics_as_an_uninterrupted_run(pretrained, tmp_path):
    common = dict(reg="bc", n_init_episodes=4, save_freq=1, env_kwargs={"success_distance": 1.2})
    full = Finetuner(make_cfg(pretrained, tmp_path / "full", total_env_steps=120, **common))
    try:
        full.run()
    finally:
        full.close()
    rows = read_metrics(tmp_path / "full" / "metrics.csv")
    train_rows = [r for r in rows if r["phase"] == "train"]
    assert len(train_rows) >= 3
    stop_at = int(train_rows[1]["env_steps"])  # interrupt after the 2nd fine-tune iteration
    part = Finetuner(make_cfg(pretrained, tmp_path / "part", total_env_steps=stop_at, **common))
    try:
        part.run()
    finally:
        part.close()
    resumed = Finetuner(make_cfg(pretrained, tmp_path / "part", total_env_steps=120, resume=True, **common))
    try:
        assert resumed.iteration == int(train_rows[1]["iteration"]) and len(resumed.target) > 0
        resumed.run()
    finally:
        resumed.close()
    rows_b = read_metrics(tmp_path / "part" / "metrics.csv")
    assert len(rows_b) == len(rows)
    for a, b in zip(rows, rows_b):
        a, b = _comparable(a), _comparable(b)
        assert a.keys() == b.keys()
        for k in a:
            if k == "phase":
                assert a[k] == b[k]
            else:
                assert float(b[k]) == pytest.approx(float(a[k]), rel=1e-4, abs=1e-6), k
    assert (tmp_path / "part" / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").exists()


def test_crashed_env_worker_is_restarted(pretrained, tmp_path):
    marker = tmp_path / "crashed"
    cfg = make_cfg(
        pretrained, tmp_path / "run", reg="none", n_envs=2, async_envs=True, env_timeout_s=30,
        env_kwargs={"crash_at_step": 6, "crash_marker": str(marker)},
    )  # fmt: skip
    trainer = Finetuner(cfg)
    try:
        episodes = trainer.rollout()
        assert marker.exists(), "the worker never crashed: the test did not test anything"
        assert trainer.env_restarts == 1 and len(episodes) >= 2
        assert int(trainer.storage.env_steps.sum()) > 0
    finally:
        trainer.close()
    assert os.path.exists(marker)


def test_learning_curve_starts_with_the_pretrained_planner(pretrained, tmp_path):
    """With evaluation on, row 0 of metrics.csv is the pre-trained planner's evaluation at 0 env steps."""
    cfg = make_cfg(
        pretrained, tmp_path / "run", reg="none", total_env_steps=64, eval_freq=0, n_eval_episodes=2
    )
    trainer = Finetuner(cfg)
    try:
        trainer.run()
    finally:
        trainer.close()
    rows = read_metrics(tmp_path / "run" / "metrics.csv")
    first, last = rows[0], rows[-1]
    assert (first["phase"], first["iteration"], first["env_steps"]) == ("pretrained", "0", "0")
    assert 0.0 <= float(first["eval_success_rate"]) <= 1.0 and first["eval_return"] != ""
    assert last["phase"] == "train" and last["eval_success_rate"] != ""  # and the final evaluation


def test_pipelined_env_groups_fill_the_same_slots_as_one_group(pretrained, tmp_path):
    """The toy env's observations depend only on its seed (success_distance=0: no early ends), so a rollout
    split into pipelined groups must store exactly the observations of an unsplit one, env by env."""
    stored = {}
    for groups in (1, 2):
        cfg = make_cfg(
            pretrained, tmp_path / f"g{groups}", n_envs=3, async_envs=True, env_groups=groups,
            env_kwargs={"success_distance": 0.0},
        )  # fmt: skip
        trainer = Finetuner(cfg)
        try:
            envs = trainer.train_env
            assert [s.stop - s.start for s in envs.slices] == ([3] if groups == 1 else [2, 1])
            assert [v.num_envs for v in envs.groups] == [s.stop - s.start for s in envs.slices]
            trainer.rollout()
            st = trainer.storage
            stored[groups] = (st.obs["observation.state"].clone(), st.next_obs["observation.state"].clone())
            # every env executed every chunk of its 8-step episode and ended it at the last chunk
            assert st.env_steps.tolist() == [[4, 4, 4], [4, 4, 4]]
            assert st.dones.tolist() == [[False] * 3, [True] * 3]
        finally:
            trainer.close()
    for a, b in zip(stored[1], stored[2], strict=True):
        assert torch.equal(a, b)
    assert not torch.equal(stored[1][0][:, 0], stored[1][0][:, 1])  # envs differ: the check has teeth
