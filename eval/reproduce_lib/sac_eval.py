"""Deterministic evaluation of a saved SAC model (`<task>_sac.zip` from `lerobot-sodp-collect`, sb3 or sbx).

    python eval/reproduce_lib/sac_eval.py --model=DIR/reach-v3_sac.zip --task=reach-v3 --n_episodes=20 \
        --seed=100000 --output=OUT/eval_info.json

SAC acts on `state_vector()` (what it was trained on) in `MetaworldStateEnvConfig(task=T).make_single_env()`;
episode i resets with seed + i. The output follows lerobot-eval's `eval_info.json` layout
(`per_group[task]["pc_success"]`), so the report reads both the same way.

It runs as a script by path, never as `eval.reproduce_lib.sac_eval`: the SAC evaluation steps' commands name
this file, and a step's command is its config hash (moving or wrapping it would make every finished one run
again). So it imports only lerobot_sodp and third-party modules, nothing of eval.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path


def evaluate_sac(model_path: Path, task: str, n_episodes: int, seed: int) -> dict:
    """Success rate (%), mean return and episode lengths of the SAC actor's mean action."""
    from lerobot_sodp.data.collection.sac_backends import load_sac
    from lerobot_sodp.data.collection.sac_policy_eval import evaluate_actor
    from lerobot_sodp.envs.metaworld_config import MetaworldStateEnvConfig

    model = load_sac(model_path)
    env = MetaworldStateEnvConfig(task=task).make_single_env()
    try:
        scores = evaluate_actor(model, env, n_episodes, seed)
    finally:
        env.close()
    group = {
        "pc_success": 100.0 * scores["success_rate"],
        "avg_sum_reward": scores["avg_return"],
        "n_episodes": n_episodes,
        "episode_lengths": scores["episode_lengths"],
    }
    return {"per_group": {task: group}, "overall": dict(group), "model": str(model_path), "seed": seed}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True, type=Path)
    ap.add_argument("--task", required=True)
    ap.add_argument("--n_episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=100_000)
    ap.add_argument("--output", required=True, type=Path)
    args = ap.parse_args()
    if not args.model.is_file():
        raise SystemExit(f"sac_eval: no SAC model at {args.model}")
    os.environ.setdefault("MUJOCO_GL", "egl")
    from lerobot_sodp.data.collection.sac_backends import limit_to_one_cpu_thread, model_backend

    limit_to_one_cpu_thread(model_backend(args.model))
    info = evaluate_sac(args.model, args.task, args.n_episodes, args.seed)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.output.with_suffix(".tmp")
    tmp.write_text(json.dumps(info, indent=2) + "\n")
    os.replace(tmp, args.output)
    g = info["per_group"][args.task]
    print(f"SAC {args.task}: {g['pc_success']:.1f}% success over {args.n_episodes} episodes")


if __name__ == "__main__":
    main()
