"""How much of a gap between the fine-tuner's in-loop evaluation and lerobot-eval is the initial noise?

    .venv/bin/python -m eval.eval_noise --policy_path=<checkpoint> --task=reach-v3 --ddim_steps=5

One checkpoint, one task, the same env seeds (--seed, --seed+1, ...) in every arm:
- `in-loop`: the fine-tuner's `evaluate_policy` (deterministic DDIM, the initial noise fixed per seed);
- `lerobot, in-loop noise`: LeRobot's own `eval_policy` fed that same noise (it must score the same
  episodes: the two loops are one protocol, tests/test_finetune_evaluation.py);
- `lerobot, noise offset k`: the same, the noise generators seeded k higher (other fixed draws);
- `lerobot, fresh noise`: LeRobot's `eval_policy` as lerobot-eval runs it (noise from the global RNG).
The spread over the noise arms is what the draw of the initial noise alone moves a success rate by.
"""

from __future__ import annotations

import argparse
import contextlib
import json
from collections.abc import Iterable

import torch

from lerobot_sodp.envs.metaworld_config import MetaworldStateEnvConfig
from lerobot_sodp.envs.split_calls import SplitVectorEnv
from lerobot_sodp.envs.vector import make_eval_envs
from lerobot_sodp.finetune.evaluation import chunk_noise, evaluate_policy
from lerobot_sodp.finetune.run import _make_env
from lerobot_sodp.policy_inputs import ObservationAdapter


def load(policy_path: str, ddim_steps: int | None):
    """The checkpoint as the fine-tuner evaluates it: its EMA weights, at `ddim_steps` DDIM steps."""
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_sodp.configuration_sodp import SODPConfig
    from lerobot_sodp.modeling_sodp import SODPPolicy

    cfg = SODPConfig.from_pretrained(policy_path)
    cfg.device = "cpu"
    if ddim_steps:
        cfg.num_inference_steps = ddim_steps
    policy = SODPPolicy.from_pretrained(policy_path, config=cfg)
    policy.load_ema_into_model()
    policy.copy_weights_to_ema()
    policy.eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=policy_path)
    return policy, pre, post


@contextlib.contextmanager
def in_loop_noise(policy, n_envs: int, first_seeds: Iterable[int]):
    """Feed `policy` the in-loop evaluation's noise under LeRobot's eval_policy: at each rollout's reset a
    generator seeded with the next of `first_seeds`, one `chunk_noise` draw per planned chunk."""
    own_reset, own_chunk = policy.reset, policy.predict_action_chunk
    seeds, state = iter(first_seeds), {}

    def reset():
        own_reset()
        state["gen"] = torch.Generator().manual_seed(next(seeds))

    def chunk(batch, noise=None):
        return own_chunk(batch, noise=chunk_noise(state["gen"], n_envs, policy.config))

    policy.reset, policy.predict_action_chunk = reset, chunk
    try:
        yield
    finally:
        policy.reset, policy.predict_action_chunk = own_reset, own_chunk


def lerobot_success(policy, pre, post, env_cfg, task, n_envs, n_episodes, seed, noise_offset) -> float:
    """LeRobot's eval_policy; `noise_offset` None draws fresh noise, else the in-loop noise shifted by it."""
    from lerobot.envs.factory import make_env_pre_post_processors
    from lerobot.scripts.lerobot_eval import eval_policy

    rounds = range(seed + (noise_offset or 0), seed + (noise_offset or 0) + n_episodes, n_envs)
    noise = contextlib.nullcontext() if noise_offset is None else in_loop_noise(policy, n_envs, rounds)
    env = make_eval_envs(env_cfg, n_envs, use_async=False)[task][0]
    env_pre, env_post = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=policy.config)
    try:
        torch.manual_seed(seed)
        with noise, torch.no_grad():
            info = eval_policy(env, policy, env_pre, env_post, pre, post, n_episodes, start_seed=seed)
    finally:
        env.close()
    return float(info["aggregated"]["pc_success"])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m eval.eval_noise",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--policy_path", required=True)
    ap.add_argument("--task", default="reach-v3", help="one Meta-World task")
    ap.add_argument("--ddim_steps", type=int, help="default: the checkpoint's own num_inference_steps")
    ap.add_argument("--n_episodes", type=int, default=50)
    ap.add_argument("--n_envs", type=int, default=10, help="episodes per round (n_episodes is a multiple)")
    ap.add_argument("--seed", type=int, default=100_000, help="the first episode's env seed")
    ap.add_argument("--offsets", type=int, nargs="*", default=[1000, 2000, 3000])
    args = ap.parse_args(argv)
    if args.n_episodes % args.n_envs:
        ap.error(f"--n_episodes ({args.n_episodes}) must be a multiple of --n_envs ({args.n_envs})")
    torch.set_num_threads(1)
    policy, pre, post = load(args.policy_path, args.ddim_steps)
    env_cfg = MetaworldStateEnvConfig(task=args.task, render_frames=False, render_size=64)
    vec = SplitVectorEnv(_make_env(env_cfg, policy.config, False, [args.task] * args.n_envs))
    try:
        adapter = ObservationAdapter(pre, policy.observation_keys)
        rate = evaluate_policy(vec, policy, adapter, post, args.n_episodes, args.seed, None)
    finally:
        vec.close()
    arms = {"in-loop": 100 * rate["eval_success_rate"]}
    run = (policy, pre, post, env_cfg, args.task, args.n_envs, args.n_episodes, args.seed)
    arms["lerobot, in-loop noise"] = lerobot_success(*run, noise_offset=0)
    for k in args.offsets:
        arms[f"lerobot, noise offset {k}"] = lerobot_success(*run, noise_offset=k)
    arms["lerobot, fresh noise"] = lerobot_success(*run, noise_offset=None)
    steps = policy.config.num_inference_steps
    print(f"{args.task}, {args.n_episodes} episodes from env seed {args.seed}, {steps} DDIM steps:")
    for name, value in arms.items():
        print(f"  {name:28s} {value:5.1f}%")
    print(json.dumps(arms))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
