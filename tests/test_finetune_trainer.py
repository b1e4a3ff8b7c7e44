"""The fine-tune trainer on the toy target env (seconds per run) from a real lerobot-train checkpoint."""

import copy
import json
import logging
import math
import os

import pytest
import torch
from helpers import HUNG_WORKER_S, assert_same_rows, make_cfg

from lerobot_sodp.finetune import objectives as obj
from lerobot_sodp.finetune.buffers import episode_segments
from lerobot_sodp.finetune.config import PretrainDatasetConfig
from lerobot_sodp.finetune.metrics import read_metrics
from lerobot_sodp.finetune.run import FinetuneRun
from lerobot_sodp.finetune.storage import PairBatch
from lerobot_sodp.finetune.trainer import (
    add_successes,
    compute_advantages,
    evaluate,
    iterate,
    regulariser_data,
    rollout,
    save,
    seeding_due,
    train,
    update_step,
)
from lerobot_sodp.finetune.update import apply_gradients, regulariser_loss
from lerobot_sodp.scripts.finetune import start_run


def _grads(trainer: FinetuneRun, loss: torch.Tensor) -> torch.Tensor:
    trainer.learner.optimizers["planner"].zero_grad(set_to_none=True)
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
    trainer = start_run(cfg)
    try:
        rows = [iterate(trainer) for _ in range(9)]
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
    trainer = start_run(cfg)
    try:
        row = iterate(trainer)
        segs = episode_segments(trainer.storage.dones, trainer.storage.chunk_success)
        expected = sum(stop - start for _, start, stop, success, _ in segs if success)
        # seeding env steps are part of the budget, and said apart
        assert row["phase"] == "seed" and row["env_steps"] == row["seed_env_steps"] > 0
        assert any(s[3] for s in segs) and not all(s[3] for s in segs), "need a mix of outcomes"
        assert len(trainer.target) == expected
        while seeding_due(trainer.ft, trainer.counters, trainer.target, trainer.tasks, trainer.procs):
            iterate(trainer)
        assert trainer.counters.local_seed_episodes >= 6
        assert iterate(trainer)["phase"] == "train"
    finally:
        trainer.close()


def test_nan_loss_skips_the_update_and_never_reaches_a_checkpoint(pretrained, tmp_path):
    trainer = start_run(make_cfg(pretrained, tmp_path / "run", reg="none"))
    try:
        rollout(trainer)
        before = [p.detach().clone() for p in trainer.policy.model.parameters()]
        adv = torch.full_like(trainer.storage.rewards, float("nan"))
        stats = update_step(trainer, adv, torch.zeros_like(adv))
        assert stats["updates"] == 0 and stats["skipped_updates"] > 0
        assert all(torch.equal(a, b) for a, b in zip(before, trainer.policy.model.parameters()))
        path = save(trainer)
        from safetensors.torch import load_file

        weights = load_file(path / "pretrained_model" / "model.safetensors")
        assert all(torch.isfinite(w).all() for w in weights.values() if w.is_floating_point())
        # a poisoned weight is refused outright
        with torch.no_grad():
            next(trainer.policy.model.parameters()).view(-1)[0] = float("nan")
        with pytest.raises(RuntimeError, match="NaN"):
            save(trainer)
    finally:
        trainer.close()


@pytest.mark.parametrize("reg", ["bc", "kl", "pretrain"])
def test_each_regulariser_changes_the_gradient(pretrained, tmp_path, reg):
    extra = {}
    if reg == "pretrain":
        extra["pretrain_dataset"] = PretrainDatasetConfig(
            repo_id="local/ft", root=str(pretrained.parents[3] / "pretrain_data")
        )
    trainer = start_run(make_cfg(pretrained, tmp_path / "run", reg=reg, **extra))
    try:
        rollout(trainer)
        st = trainer.storage
        if reg == "bc":
            trainer.target.add_episode(
                trainer.tasks[0], {k: v[:, 0] for k, v in st.obs.items()}, st.chains[:, 0, -1]
            )
        if reg == "kl":  # at the start the fine-tuned copy equals the reference: drift it first
            with torch.no_grad():
                for p in trainer.policy.model.parameters():
                    p.add_(0.05 * torch.randn_like(p))
        obs = {k: v[:, 0] for k, v in st.obs.items()}
        chains = st.chains[:, 0]
        adv = torch.randn(chains.shape[0])
        # the update's minibatch: every (chunk, fine-tuned step) pair of env 0
        n_ft = len(trainer.chain.ft_indices)
        chunk, k = torch.arange(len(chains)).repeat_interleave(n_ft), torch.arange(n_ft).repeat(len(chains))
        pair_obs = {key: v[chunk] for key, v in obs.items()}
        x_t = chains[chunk, torch.tensor(trainer.chain.ft_indices)[k]]

        def ppo():
            return (
                -adv.unsqueeze(1) * (trainer.chain.log_probs(obs, chains) - st.log_probs[:, 0]).exp()
            ).mean()

        g_none = _grads(trainer, ppo())
        batch = PairBatch(chunk=chunk, step=k, obs=pair_obs, x_t=x_t, x_next=None, old_log_probs=None)
        data = regulariser_data(trainer)
        reg_loss = regulariser_loss(trainer.ft.reg, trainer.chain, data, batch, trainer.device)
        assert reg_loss is not None and math.isfinite(reg_loss.item()) and reg_loss.item() > 0
        g_reg = _grads(trainer, ppo() + reg_loss)
        assert not torch.allclose(g_none, g_reg, atol=1e-7)
    finally:
        trainer.close()
    none = start_run(make_cfg(pretrained, tmp_path / "none", reg="none"))
    try:
        assert regulariser_loss(none.ft.reg, none.chain, regulariser_data(none), None, none.device) is None
    finally:
        none.close()


def test_bc_only_objective_has_no_ppo_term(pretrained, tmp_path):
    trainer = start_run(make_cfg(pretrained, tmp_path / "run", objective="bc_only", reg="bc",
                                 n_init_episodes=4, env_kwargs={"success_distance": 1.5}))  # fmt: skip
    try:
        while seeding_due(trainer.ft, trainer.counters, trainer.target, trainer.tasks, trainer.procs):
            iterate(trainer)
        assert len(trainer.target) > 0
        before = [p.detach().clone() for p in trainer.policy.model.parameters()]
        row = iterate(trainer)
        assert "loss_ppo" not in row and row["loss_reg"] > 0 and row["updates"] > 0
        assert not all(torch.equal(a, b) for a, b in zip(before, trainer.policy.model.parameters()))
        # EMA (used by inference, evaluation and checkpoints) follows the fine-tuned weights
        for a, b in zip(trainer.policy.model.parameters(), trainer.policy.ema_model.parameters()):
            assert torch.equal(a, b)
    finally:
        trainer.close()


def test_resume_gives_the_same_metrics_as_an_uninterrupted_run(pretrained, tmp_path):
    common = dict(reg="bc", n_init_episodes=4, save_freq=1, env_kwargs={"success_distance": 1.2})
    full = start_run(make_cfg(pretrained, tmp_path / "full", total_env_steps=120, **common))
    try:
        train(full)
    finally:
        full.close()
    rows = read_metrics(tmp_path / "full" / "metrics.csv")
    train_rows = [r for r in rows if r["phase"] == "train"]
    assert len(train_rows) >= 3
    stop_at = int(train_rows[1]["env_steps"])  # interrupt after the 2nd fine-tune iteration
    part = start_run(make_cfg(pretrained, tmp_path / "part", total_env_steps=stop_at, **common))
    try:
        train(part)
    finally:
        part.close()
    resumed = start_run(make_cfg(pretrained, tmp_path / "part", total_env_steps=120, resume=True, **common))
    try:
        assert resumed.counters.iteration == int(train_rows[1]["iteration"]) and len(resumed.target) > 0
        train(resumed)
    finally:
        resumed.close()
    rows_b = read_metrics(tmp_path / "part" / "metrics.csv")
    assert len(rows_b) == len(rows)
    # a GAE run (the default) logs its critic's fit and the reward scale; both continue across the resume,
    # so the rows after it can only match if the critic, its optimizer and the scaler were restored
    assert all(r["explained_variance"] != "" and float(r["return_scale"]) > 0 for r in train_rows)
    assert_same_rows(rows, rows_b)
    assert (tmp_path / "part" / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").exists()


def test_a_checkpoint_with_the_old_seeding_counter_name_resumes(pretrained, tmp_path):
    """Checkpoints written before the per-process seeding counter was named `local_seed_episodes` hold it as
    `seed_episodes`: such a run resumes with that count, so its seeding does not start again."""
    common = dict(reg="bc", n_init_episodes=4, save_freq=1, env_kwargs={"success_distance": 1.2})
    run = start_run(make_cfg(pretrained, tmp_path / "run", total_env_steps=32, **common))
    try:
        path = train(run)
        saved = run.counters
    finally:
        run.close()
    assert saved.local_seed_episodes == 4 and saved.iteration == 1
    state_file = path / "training_state" / "finetune_state_rank0.pt"
    state = torch.load(state_file, weights_only=False)
    state["counters"]["seed_episodes"] = state["counters"].pop("local_seed_episodes")
    torch.save(state, state_file)
    resumed = start_run(make_cfg(pretrained, tmp_path / "run", total_env_steps=64, resume=True, **common))
    try:
        assert resumed.counters == saved
        train(resumed)
    finally:
        resumed.close()
    assert [r["phase"] for r in read_metrics(tmp_path / "run" / "metrics.csv")] == ["seed", "train"]


def test_build_run_leaves_the_callers_config_and_the_process_settings_as_they_are(pretrained, tmp_path):
    """The run holds its own copy of the config (chain steps, device resolved); threads, the denormal flush
    and the seeds are the console script's to set (`finetune.process.configure_process`)."""
    from lerobot_sodp.finetune.checkpoint import config_record
    from lerobot_sodp.finetune.process import open_processes
    from lerobot_sodp.finetune.run import build_run

    cfg = make_cfg(pretrained, tmp_path / "run", reg="none", ddim_steps=3, torch_threads=1)
    before = config_record(cfg)
    torch.set_num_threads(2)
    tiny = torch.tensor([1e-40], dtype=torch.float32)  # a subnormal fp32 number
    run = build_run(cfg, open_processes("cpu"), None)
    try:
        assert run.cfg.policy.num_inference_steps == run.chain.num_steps == 3
        assert config_record(cfg) == before and cfg.policy.num_inference_steps == 10
        assert torch.get_num_threads() == 2 and (tiny * 1.0).item() != 0.0
    finally:
        run.close()


def test_a_stop_in_a_rollout_writes_one_checkpoint_of_the_iteration_before(pretrained, tmp_path, caplog):
    """What SIGINT/SIGTERM during the first rollout leaves (the handler sets `stop_requested`): the rollout
    is dropped and the state before it is saved, once."""
    run = start_run(make_cfg(pretrained, tmp_path / "run", reg="none", total_env_steps=64))
    try:
        run.stop_requested = True
        with caplog.at_level(logging.INFO, logger="lerobot_sodp.finetune.trainer"):
            path = train(run)
    finally:
        run.close()
    saves = [r.getMessage() for r in caplog.records if r.getMessage().startswith("Checkpoint ")]
    assert saves == [f"Checkpoint {path}"] and run.counters.env_steps == 0
    assert json.loads((path / "training_state" / "training_step.json").read_text())["step"] == 0


def test_crashed_env_worker_is_restarted(pretrained, tmp_path):
    marker = tmp_path / "crashed"
    cfg = make_cfg(
        pretrained, tmp_path / "run", reg="none", n_envs=2, async_envs=True, env_timeout_s=HUNG_WORKER_S,
        env_kwargs={"crash_at_step": 6, "crash_marker": str(marker)},
    )  # fmt: skip
    trainer = start_run(cfg)
    try:
        episodes = rollout(trainer)
        assert marker.exists(), "the worker never crashed: the test did not test anything"
        assert trainer.counters.env_restarts == 1 and len(episodes) >= 2
        assert int(trainer.storage.env_steps.sum()) > 0
    finally:
        trainer.close()
    assert os.path.exists(marker)


def test_learning_curve_starts_with_the_pretrained_planner(pretrained, tmp_path):
    """With evaluation on, row 0 of metrics.csv is the pre-trained planner's evaluation at 0 env steps."""
    cfg = make_cfg(
        pretrained, tmp_path / "run", reg="none", total_env_steps=64, eval_freq=0, n_eval_episodes=2
    )
    trainer = start_run(cfg)
    try:
        train(trainer)
    finally:
        trainer.close()
    rows = read_metrics(tmp_path / "run" / "metrics.csv")
    first, last = rows[0], rows[-1]
    assert (first["phase"], first["iteration"], first["env_steps"]) == ("pretrained", "0", "0")
    # the evaluation is deterministic: the untouched planner's own scores, as a fresh run measures them
    fresh = start_run(make_cfg(pretrained, tmp_path / "fresh", reg="none", n_eval_episodes=2))
    try:
        expected = evaluate(fresh)
    finally:
        fresh.close()
    assert float(first["eval_success_rate"]) == expected["eval_success_rate"]
    assert float(first["eval_return"]) == pytest.approx(expected["eval_return"], rel=1e-5)  # CSV: 6 digits
    assert float(last["eval_return"]) != pytest.approx(expected["eval_return"], rel=1e-5)  # after training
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
        trainer = start_run(cfg)
        try:
            envs = trainer.train_env
            assert [s.stop - s.start for s in envs.slices] == ([3] if groups == 1 else [2, 1])
            assert [v.num_envs for v in envs.groups] == [s.stop - s.start for s in envs.slices]
            rollout(trainer)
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


def _snapshot(trainer: FinetuneRun) -> dict:
    return copy.deepcopy(
        {
            "planner": trainer.policy.model.state_dict(),
            "critic": trainer.learner.critic.state_dict(),
            "optimizers": {k: o.state_dict() for k, o in trainer.learner.optimizers.items()},
        }
    )


def _restore_snapshot(trainer: FinetuneRun, snap: dict) -> None:
    trainer.policy.model.load_state_dict(snap["planner"])
    trainer.learner.critic.load_state_dict(snap["critic"])
    for k, o in trainer.learner.optimizers.items():
        o.load_state_dict(copy.deepcopy(snap["optimizers"][k]))


def test_a_huge_critic_loss_does_not_shrink_the_planner_step(pretrained, tmp_path):
    """Planner and critic are clipped and stepped apart: scaling the critic's loss by 1e8 leaves the
    planner's update exactly as it was (with one shared norm clip it would all but vanish)."""
    trainer = start_run(make_cfg(pretrained, tmp_path / "run", reg="none"))
    try:
        rollout(trainer)
        adv, ret, _ = compute_advantages(trainer)
        st = trainer.storage
        obs = {k: v[:, 0].clone() for k, v in st.obs.items()}
        chains, old = st.chains[:, 0], st.log_probs[:, 0]
        snap = _snapshot(trainer)
        steps = {}
        for scale in (1.0, 1e8):
            _restore_snapshot(trainer, snap)
            new = trainer.chain.log_probs(obs, chains)
            learner = trainer.learner
            ppo, _ = obj.ppo_loss(new, old, adv[:, 0], learner.clip_eps, learner.log_prob_scale)
            feats = obj.StateCritic.features(obs, trainer.policy.config.state_input_keys)
            critic = scale * (trainer.learner.critic(feats) - ret[:, 0]).pow(2).mean()
            norms = apply_gradients(trainer.learner, ppo, critic, trainer.ft.max_grad_norm)
            assert norms is not None and norms["critic_grad_norm"] > 0
            steps[scale] = [
                (p - snap["planner"][k]).clone() for k, p in trainer.policy.model.state_dict().items()
            ]
        assert any(d.abs().sum() > 0 for d in steps[1.0])
        for a, b in zip(steps[1.0], steps[1e8], strict=True):
            assert torch.equal(a, b)
    finally:
        trainer.close()


def test_critic_warmup_iterations_train_the_critic_only(pretrained, tmp_path):
    trainer = start_run(make_cfg(pretrained, tmp_path / "run", reg="none", critic_warmup_iterations=1))
    try:
        planner = [p.detach().clone() for p in trainer.learner.planner_params]
        critic = [p.detach().clone() for p in trainer.learner.critic_params]
        row = iterate(trainer)
        assert row["critic_warmup"] == 1 and "loss_ppo" not in row and row["loss_value"] > 0
        assert all(torch.equal(a, b) for a, b in zip(planner, trainer.learner.planner_params, strict=True))
        assert not all(torch.equal(a, b) for a, b in zip(critic, trainer.learner.critic_params, strict=True))
        row = iterate(trainer)
        assert row["critic_warmup"] == 0 and "loss_ppo" in row
        after = trainer.learner.planner_params
        assert not all(torch.equal(a, b) for a, b in zip(planner, after, strict=True))
    finally:
        trainer.close()


@pytest.mark.parametrize("end_on_success", [False, True])
def test_training_episodes_run_to_the_time_limit_unless_end_on_success(pretrained, tmp_path, end_on_success):
    """Every action succeeds (success_distance 100): full-length training episodes are truncated at the time
    limit (bootstrapped), episodes that end on success are terminated after one chunk."""
    cfg = make_cfg(
        pretrained, tmp_path / "run", reg="none", n_envs=2, end_on_success=end_on_success,
        env_kwargs={"success_distance": 100.0, "episode_length": 8},
    )  # fmt: skip
    trainer = start_run(cfg)
    try:
        episodes = rollout(trainer)
        st = trainer.storage
        assert all(e["success"] for e in episodes)
        if end_on_success:
            assert st.terminated.all() and not st.truncated.any()
            assert all(e["length"] == 1 for e in episodes)
        else:
            assert st.truncated[-1].all() and not st.terminated.any() and not st.dones[0].any()
            assert all(e["length"] == 8 for e in episodes)
            # the window a truncated episode ended on is kept for the bootstrap, and it is not the next
            # episode's first window
            assert not torch.equal(st.final_obs["observation.state"][-1], st.next_obs["observation.state"])
        # evaluation keeps the env config's own episode end (terminate_on_success=True)
        assert evaluate(trainer)["eval_success_rate"] == 1.0
        assert trainer.eval_env.vec.call("terminate_on_success") == (True,) * trainer.eval_env.num_envs
    finally:
        trainer.close()


def test_seeding_goes_on_until_a_success_or_its_budget(pretrained, tmp_path):
    """No action ever succeeds: seeding runs past n_init_episodes up to max_init_episodes; the bc_only run
    then reports its regulariser as a no-op (0 updates) instead of training on nothing."""
    cfg = make_cfg(
        pretrained, tmp_path / "run", objective="bc_only", reg="bc", n_envs=4, n_init_episodes=2,
        max_init_episodes=12, env_kwargs={"success_distance": 0.0},
    )  # fmt: skip
    trainer = start_run(cfg)
    try:
        phases = []
        while seeding_due(trainer.ft, trainer.counters, trainer.target, trainer.tasks, trainer.procs):
            phases.append(iterate(trainer)["phase"])
        assert phases == ["seed"] * 3 and trainer.counters.local_seed_episodes == 12
        row = iterate(trainer)
        assert row["phase"] == "train" and row["reg_updates"] == 0 and row["updates"] == 0
    finally:
        trainer.close()


def test_logprob_actions_clip_schedule_and_reward_scale_options(pretrained, tmp_path):
    runs = {}
    for name, extra in {
        "executed": {},
        "chunk": {"logprob_actions": "chunk"},
        "raw": {"running_reward_scale": False},
    }.items():
        trainer = start_run(make_cfg(pretrained, tmp_path / name, reg="none", clip_eps=0.05,
                                     clip_eps_base=0.005, gamma_denoising=0.5, **extra))  # fmt: skip
        try:
            rollout(trainer)
            _, ret, _ = compute_advantages(trainer)
            runs[name] = (trainer.storage.chains.clone(), trainer.storage.log_probs.clone(), ret, trainer)
        finally:
            trainer.close()
    executed, chunk, raw = runs["executed"], runs["chunk"], runs["raw"]
    assert torch.equal(executed[0], chunk[0])  # the same chains (the mask does not change sampling) ...
    assert not torch.allclose(executed[1], chunk[1])  # ... but their log-probs cover other dims
    cfg = executed[3].policy.config
    assert executed[3].learner.log_prob_scale == 1 / (cfg.n_action_steps * 4)
    assert chunk[3].learner.log_prob_scale == 1 / (cfg.horizon * 4)
    assert not torch.allclose(executed[2], raw[2])  # the running scale changes the critic's targets
    assert raw[3].return_scaler is None and executed[3].return_scaler.std != 1.0
    k = len(executed[3].chain.ft_indices)
    assert executed[3].learner.clip_eps[0].item() == pytest.approx(0.005)
    assert executed[3].learner.clip_eps[-1].item() == pytest.approx(0.05)
    assert executed[3].learner.step_weights.tolist() == pytest.approx([0.5 ** (k - 1 - i) for i in range(k)])


def test_an_env_config_outside_the_contract_is_refused(pretrained, tmp_path):
    """LeRobot's own (pixel) `metaworld` env, a likely slip for `metaworld_state`."""
    from lerobot.envs.configs import MetaworldEnv

    cfg = make_cfg(pretrained, tmp_path / "run")
    cfg.env = MetaworldEnv()
    with pytest.raises(TypeError, match=r"--env.type=metaworld .*FinetuneEnvConfig \(task_names"):
        cfg.validate()


def test_target_until_success_keeps_an_episode_up_to_its_first_success(pretrained, tmp_path):
    """Hand-made outcomes on a real rollout's storage: env 0 succeeds first in chunk 0 of 2, env 1 never."""
    sizes = {}
    for until in (False, True):
        trainer = start_run(make_cfg(pretrained, tmp_path / f"u{until}", reg="bc", n_envs=2,
                                     target_until_success=until))  # fmt: skip
        try:
            rollout(trainer)
            st = trainer.storage
            st.chunk_success[:] = torch.tensor([[True, False], [True, False]])
            st.terminated[:] = False
            st.truncated[:] = torch.tensor([[False, False], [True, True]])
            add_successes(trainer.target, trainer.env_tasks, st, trainer.ft.target_until_success)
            sizes[until] = len(trainer.target)
            if until:  # the kept pair is chunk 0's, with its own observation window
                assert torch.equal(trainer.target.buffers["toy"].chunks[0], st.chains[0, 0, -1])
        finally:
            trainer.close()
    assert sizes == {False: 2, True: 1}


def test_reg_timing_after_takes_the_regulariser_steps_after_the_ppo_epochs(pretrained, tmp_path):
    stats = {}
    for timing in ("joint", "after"):
        trainer = start_run(make_cfg(pretrained, tmp_path / timing, reg="bc", reg_timing=timing))
        try:
            rollout(trainer)
            st = trainer.storage
            trainer.target.add_episode(
                trainer.tasks[0], {k: v[:, 0] for k, v in st.obs.items()}, st.chains[:, 0, -1]
            )
            adv, ret, _ = compute_advantages(trainer)
            stats[timing] = update_step(trainer, adv, ret)
            n_ft = len(trainer.chain.ft_indices)
        finally:
            trainer.close()
    # 2 epochs over the (chunk, step) pairs of 2 chunks x 4 envs, in minibatches of 16 pairs
    minibatches = 2 * math.ceil(8 * n_ft / 16)
    # joint: one step per minibatch with PPO + BC + critic; after: the PPO/critic steps, then as many BC steps
    assert stats["joint"]["updates"] == minibatches and stats["joint"]["reg_updates"] == minibatches
    assert stats["after"]["updates"] == 2 * minibatches and stats["after"]["reg_updates"] == minibatches


def test_a_sampler_without_a_std_floor_is_refused(pretrained, tmp_path):
    cfg = make_cfg(pretrained, tmp_path / "run")
    cfg.policy.chain_min_std = 0.0
    with pytest.raises(ValueError, match=r"--policy.chain_min_std .* must be > 0"):
        cfg.validate()
