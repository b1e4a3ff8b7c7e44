"""lerobot-sodp-finetune on reach-v3 with a probe on its advantage and update phases (a diagnosis script,
not part of the package): do the chunks point the hand at the goal, do the advantages reward the ones that
do, and does an update carry that to new observations?

Per iteration it prints (`PROBE` lines): the mean cosine between each chunk's executed xyz action (mean over
its rows, in the env's units) and the hand->goal vector of the window it was sampled from; Spearman
correlations of the advantage with that cosine and of the critic's value with the hand-goal distance; the
cosine, distance and largest normalised observation per chunk index; and, around each planner update, the
cosine of chunks re-sampled on the batch's own windows and on 256 held-out dataset windows (stochastic chain
and LeRobot's deterministic sampler; windows of frames t-1, t as the env gives them, and of frame t twice as
at an episode's start). `ORACLE=1` replaces the advantages by the whitened cosine itself.

    ORACLE=1 MUJOCO_GL=egl python eval/results/diffusion_reach/diagnosis/reach_probe.py PRETRAINED \
      DATASET_ROOT --env.type=metaworld_state --env.task=reach-v3 --env.split_state=true ...
"""

import os
import sys
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file
from scipy.stats import spearmanr

from lerobot_sodp.finetune import trainer
from lerobot_sodp.scripts import finetune as finetune_script

STATE, ENV = "observation.state", "observation.environment_state"


def cosine(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.nn.functional.cosine_similarity(a, b, dim=-1)


def numbers(values, fmt: str) -> str:
    return " ".join(format(float(v), fmt) for v in values)


def main() -> None:
    pretrained, dataset_root = Path(sys.argv[1]), Path(sys.argv[2])
    stats = load_file(next(pretrained.glob("policy_preprocessor_step_*_normalizer_processor.safetensors")))

    def unnormalise(key: str, x: torch.Tensor) -> torch.Tensor:  # MIN_MAX: [-1, 1] -> [min, max]
        return (x + 1) / 2 * (stats[f"{key}.max"] - stats[f"{key}.min"]) + stats[f"{key}.min"]

    def xyz_action(chunks: torch.Tensor, executed: slice) -> torch.Tensor:
        return unnormalise("action", chunks[..., executed, :])[..., :3].clamp(-1, 1).mean(-2)

    def to_goal(obs: dict) -> torch.Tensor:
        goal = unnormalise(ENV, obs[ENV][..., -1, :])[..., -3:]
        return goal - unnormalise(STATE, obs[STATE][..., -1, :])[..., :3]

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset("local/probe", root=dataset_root)
    frame_index = dataset.hf_dataset["frame_index"]
    later = [i for i in range(len(dataset)) if int(frame_index[i]) > 0]
    picked = np.random.default_rng(1).choice(later, 256, replace=False)
    # Held-out windows as the env gives them (frames t-1, t) and as an episode's first one (frame t twice).
    held_out = {}
    for name, offsets in (("consecutive", (-1, 0)), ("repeated", (0, 0))):
        frames = [[dataset[int(i) + o] for o in offsets] for i in picked]
        held_out[name] = {
            env_key: np.stack([np.stack([f[key].numpy() for f in window]) for window in frames])
            for env_key, key in (("agent_pos", STATE), ("environment_state", ENV))
        }
    last = held_out["repeated"]
    held_out_goal = torch.as_tensor(last["environment_state"][:, -1, -3:] - last["agent_pos"][:, -1, :3])

    compute_advantages, update_step = trainer.compute_advantages, trainer.update_step

    def probed_advantages(run):
        adv, returns, values = compute_advantages(run)
        s, executed = run.storage, run.chain.sampler.executed
        goal = to_goal(s.obs)
        cos = cosine(xyz_action(s.chains[:, :, -1], executed), goal)
        dist = goal.norm(dim=-1)
        line = (f"PROBE it={run.counters.iteration} mean cos {cos.mean():+.3f} "
                f"spearman(A, cos) {spearmanr(adv.flatten(), cos.flatten())[0]:+.3f}")  # fmt: skip
        if values is not None:
            line += f" spearman(V, dist) {spearmanr(values.flatten(), dist.flatten())[0]:+.3f}"
        print(line, flush=True)
        largest = s.obs[STATE][:, :, -1].abs().amax(-1).mean(1)
        print(f"PROBE by chunk: cos {numbers(cos.mean(1), '+.2f')} | dist {numbers(dist.mean(1), '.2f')} "
              f"| max|norm state| {numbers(largest, '.2f')}", flush=True)  # fmt: skip
        if os.environ.get("ORACLE"):
            adv = (cos - cos.mean()) / (cos.std() + 1e-8)
        return adv, returns, values

    def resampled_cos(run) -> list[float]:
        """The stochastic chain on the batch's stored windows and on both held-out kinds, then LeRobot's
        deterministic sampler on both held-out kinds."""
        s, executed, model = run.storage, run.chain.sampler.executed, run.chain.model
        stored = {k: v.flatten(0, 1) for k, v in s.obs.items()}
        torch.manual_seed(5)
        with torch.no_grad():
            out = [cosine(xyz_action(run.chain.sample(stored)[0][:, -1], executed), to_goal(stored)).mean()]
            windows = [run.adapter(held_out[name]) for name in ("consecutive", "repeated")]
            for obs in windows:
                out.append(
                    cosine(xyz_action(run.chain.sample(obs)[0][:, -1], executed), held_out_goal).mean()
                )
            for obs in windows:
                noise = torch.randn(len(picked), *model.chunk_shape)
                chunks = model.diffusion.conditional_sample(
                    len(picked), global_cond=model.encode(obs), noise=noise
                )
                out.append(cosine(xyz_action(chunks, executed), held_out_goal).mean())
        return [float(x) for x in out]

    def probed_update(run, advantages, returns, train_planner=True):
        before = resampled_cos(run) if train_planner else None
        row = update_step(run, advantages, returns, train_planner)
        if train_planner:
            after = resampled_cos(run)
            pairs = [f"{b:+.3f} -> {a:+.3f}" for b, a in zip(before, after)]
            print(f"PROBE update: stored windows stochastic {pairs[0]} | held-out stochastic: consecutive "
                  f"{pairs[1]}, repeated {pairs[2]} | held-out deterministic: consecutive {pairs[3]}, "
                  f"repeated {pairs[4]}", flush=True)  # fmt: skip
        return row

    trainer.compute_advantages, trainer.update_step = probed_advantages, probed_update
    sys.argv = ["lerobot-sodp-finetune", f"--policy.path={pretrained}", *sys.argv[3:]]
    finetune_script.main()


if __name__ == "__main__":  # the async env workers re-import this file
    main()
