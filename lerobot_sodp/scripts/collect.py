"""`lerobot-sodp-collect`: make data in our envs.

    # real sub-optimal buffers: SAC per task, full replay buffer in the flat layout + the SAC model
    lerobot-sodp-collect --behavior=sac --sac.steps=30000 --env.type=metaworld_state --env.task=mt10 \
        --output_dir=outputs/sac_buffers
    lerobot-sodp-convert --format=flat --input=outputs/sac_buffers --select=first:0.5 --root=...

    # LeRobotDatasets written directly (same features as the converter's)
    lerobot-sodp-collect --behavior=scripted --noise=0.3 --random_action_prob=0.2 \
        --env.task=reach-v3,drawer-close-v3 --n_episodes=20 --repo_id=local/scripted --root=...
    lerobot-sodp-collect --behavior=random --env.task=mt10 --n_episodes=5 --root=...
    lerobot-sodp-collect --behavior=policy --policy.path=outputs/train/.../pretrained_model --root=...
"""

import datetime
import logging
import sys
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

from lerobot.configs import parser
from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs.configs import EnvConfig
from lerobot.utils.utils import init_logging

import lerobot_sodp  # noqa: F401  (registers our env configs and the sodp policy)
from lerobot_sodp.cli_errors import one_line_errors, take_debug_flag
from lerobot_sodp.config_loading import load_policy_config
from lerobot_sodp.data.collection.sac import RunSchedule, SACSettings
from lerobot_sodp.data.collection.sac_backends import SAC_BACKENDS, limit_to_one_cpu_thread
from lerobot_sodp.data.writing.output import DatasetOutputConfig, dataset_summary
from lerobot_sodp.envs.base import task_suite
from lerobot_sodp.envs.metaworld_config import MetaworldStateEnvConfig
from lerobot_sodp.scripts._help import help_requested, print_help

logger = logging.getLogger("lerobot_sodp.collect")

BEHAVIORS = ("sac", "scripted", "random", "policy")
SAC_ENVS = ("metaworld_state", "adroit")


@dataclass
class SACConfig:
    # Environment steps of SAC training per task (its whole replay buffer is saved).
    steps: int = 30000
    # sbx (Stable Baselines' JAX SAC) or sb3 (stable-baselines3, PyTorch): same algorithm and output;
    # docs/decisions/0011-sac-implementation.md compares their speed.
    backend: str = "sbx"
    # Env steps between gradient phases, and gradient steps per phase (updates per env step =
    # gradient_steps / train_freq); docs/decisions/0011-sac-implementation.md gives the default's reasons.
    train_freq: int = 2
    gradient_steps: int = 1
    # Meta-World's protocol for the data learner: False = episodes end only at the time limit (a truncation,
    # bootstrapped), as Meta-World's SAC baselines and the MTDiff data do; True = also at the first success.
    terminate_on_success: bool = False
    # Checkpoint (model, replay buffer, recorded transitions) every N env steps, for --resume=true; 0 = never.
    # A checkpoint ends the running episode, so N is best a multiple of the episode length.
    checkpoint_every: int = 0
    # A learning-curve point every N env steps (<task>_curve.json): the actor's mean action over
    # eval_episodes episodes, episode i reset with eval_seed + i; 0 = no curve.
    eval_every: int = 0
    eval_episodes: int = 10
    eval_seed: int = 100_000
    # Steps of uniform random actions before SAC starts learning.
    learning_starts: int = 1000
    # SGD minibatch size.
    batch_size: int = 256
    # Adam learning rate.
    learning_rate: float = 3e-4
    # Hidden sizes of the actor and critics.
    net_arch: list[int] = field(default_factory=lambda: [256, 256])
    # Discount factor.
    gamma: float = 0.99
    # Also save SB3's own replay-buffer pickle (<task>_replay_buffer.pkl, readable by --format=sb3).
    save_sb3_buffer: bool = False

    def validate(self) -> None:
        if self.backend not in SAC_BACKENDS:
            raise ValueError(f"--sac.backend must be one of {SAC_BACKENDS}, got {self.backend!r}")
        for name in ("steps", "train_freq", "gradient_steps", "eval_episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"--sac.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("checkpoint_every", "eval_every"):
            if getattr(self, name) < 0:
                raise ValueError(f"--sac.{name} must be >= 0 (0 = never), got {getattr(self, name)}")

    def settings(self) -> SACSettings:
        values = {f.name: getattr(self, f.name) for f in fields(SACSettings)}
        return SACSettings(**{**values, "net_arch": tuple(self.net_arch)})

    def schedule(self) -> RunSchedule:
        return RunSchedule(self.checkpoint_every, self.eval_every, self.eval_episodes, self.eval_seed)


@dataclass
class CollectConfig(DatasetOutputConfig):
    # Env to collect in (--env.type=metaworld_state, the default, adroit, or LeRobot's pusht with
    # --env.obs_type=environment_state_agent_pos); --env.task: a task, a comma list, mt10 or mt50.
    env: EnvConfig = field(default_factory=MetaworldStateEnvConfig)
    # Who acts: sac (train SAC, save its replay buffer), scripted (Meta-World's expert or our PushT pusher,
    # plus noise), random, policy (a LeRobot checkpoint given by --policy.path).
    behavior: str = "scripted"
    # Episodes per task (scripted, random, policy).
    n_episodes: int = 10
    # Base seed: episode j of task i resets with seed + i * n_episodes + j (no two episodes share a seed);
    # SAC trains task i with seed + i.
    seed: int = 0
    # scripted: std of the Gaussian noise added to the expert's action, as a fraction of the action range's
    # half-width (Meta-World: [-1, 1]; PushT: [0, 512] pixels).
    noise: float = 0.1
    # scripted: probability of replacing the expert's action by a uniform random one.
    random_action_prob: float = 0.0
    sac: SACConfig = field(default_factory=SACConfig)
    # policy: the checkpoint, given as --policy.path=DIR (a pretrained_model folder or Hub id).
    policy: PreTrainedConfig | None = None
    # Torch device for --behavior=policy.
    device: str = "cpu"
    # sac: folder for <task>.npz buffers and <task>_sac.zip models.
    output_dir: Path = Path("outputs/sac_buffers")
    # Dataset id for the LeRobotDataset written by scripted/random/policy.
    repo_id: str = "local/sodp_collected"
    # sac: continue each task's run from its last checkpoint (<output_dir>/<task>_checkpoints) if it has one.
    resume: bool = False

    def __post_init__(self) -> None:
        policy_path = parser.get_path_arg("policy")
        if policy_path:
            cli_overrides = parser.get_cli_overrides("policy") or []
            self.policy = load_policy_config(policy_path, cli_overrides)
            self.policy.pretrained_path = Path(policy_path)
        if self.behavior not in BEHAVIORS:
            raise ValueError(f"--behavior must be one of {BEHAVIORS}, got {self.behavior!r}")
        if self.behavior == "policy" and self.policy is None:
            raise ValueError("--behavior=policy needs --policy.path=<checkpoint folder or Hub id>")
        if self.n_episodes < 1:
            raise ValueError(f"--n_episodes must be >= 1, got {self.n_episodes}")
        if not 0.0 <= self.random_action_prob <= 1.0:
            raise ValueError(f"--random_action_prob must be in [0, 1], got {self.random_action_prob}")
        if self.noise < 0:
            raise ValueError(f"--noise must be >= 0, got {self.noise}")
        self.sac.validate()
        if self.behavior == "sac" and self.env.type not in SAC_ENVS:
            envs = " or ".join(SAC_ENVS)
            raise ValueError(f"--behavior=sac trains on --env.type={envs}, not --env.type={self.env.type}")
        if self.resume and self.behavior != "sac":
            raise ValueError(f"--resume=true is for --behavior=sac runs, not --behavior={self.behavior}")

    @classmethod
    def __get_path_fields__(cls) -> list[str]:
        """Lets the parser load the policy config from `--policy.path`."""
        return ["policy"]


def collect_sac(cfg: CollectConfig) -> list[Path]:
    """Train SAC per task; return the written buffers (<task>.npz; Adroit: <task>.zarr with point clouds)."""
    if cfg.env.type == "adroit":
        # state SAC acts; the point clouds are recorded too, in DP3's zarr layout
        from lerobot_sodp.data.collection.adroit_sac import train_sac_pointcloud as train_sac
    else:
        from lerobot_sodp.data.collection.sac import train_sac

    out = []
    for i, task in enumerate(cfg.env.task_names()):
        path = train_sac(
            cfg.env.make_single_env(task, terminate_on_success=cfg.sac.terminate_on_success),
            task,
            cfg.output_dir,
            steps=cfg.sac.steps,
            seed=cfg.seed + i,
            settings=cfg.sac.settings(),
            schedule=cfg.sac.schedule(),
            make_eval_env=lambda task=task: cfg.env.make_single_env(task),
            resume=cfg.resume,
            save_sb3_buffer=cfg.sac.save_sb3_buffer,
            overwrite=cfg.overwrite,
            progress=cfg.progress,
        )
        logger.info(f"Saved the SAC replay buffer of {task} to {path}")
        out.append(path)
    return out


def _behavior_factory(cfg: CollectConfig):
    from lerobot_sodp.data.collection import collectors

    if cfg.behavior == "random":
        return lambda task, seed: collectors.random_behavior(seed)
    if cfg.behavior == "scripted" and cfg.env.type == "pusht":
        return lambda task, seed: collectors.pusht_scripted_behavior(cfg.noise, cfg.random_action_prob, seed)
    if cfg.behavior == "scripted":
        return lambda task, seed: collectors.scripted_behavior(task, cfg.noise, cfg.random_action_prob, seed)
    from lerobot_sodp.data.collection.policy_behavior import policy_behavior

    return policy_behavior(cfg.policy, cfg.env, cfg.device)


def collect_dataset(cfg: CollectConfig) -> Path:
    """Roll out the behaviour and write a LeRobotDataset; return its root."""
    from lerobot_sodp.data.collection.collectors import collect_episodes, env_features

    cfg.refuse_existing_root()  # before the slow rollouts (DatasetOutputConfig raises a UsageError)
    suite = task_suite(cfg.env)
    tasks = suite.task_names()
    probe = suite.make_single_env(tasks[0])
    features = env_features(probe)
    probe.close()
    provenance = {
        "tool": "lerobot-sodp-collect",
        "behavior": cfg.behavior,
        "env": {"type": cfg.env.type, **{k: v for k, v in asdict(cfg.env).items() if k != "features"}},
        "tasks": tasks,
        "n_episodes_per_task": cfg.n_episodes,
        "seed": cfg.seed,
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }
    if cfg.behavior == "scripted":
        provenance.update(noise=cfg.noise, random_action_prob=cfg.random_action_prob)
    if cfg.behavior == "policy":
        provenance["policy_path"] = str(cfg.policy.pretrained_path)
    episodes = collect_episodes(
        suite.make_single_env, tasks, _behavior_factory(cfg), cfg.n_episodes, cfg.seed, cfg.progress
    )
    return cfg.write(episodes, fps=suite.fps, features=features, provenance=provenance, show_progress=False)


PROG = "lerobot-sodp-collect"

HELP = """\
usage: lerobot-sodp-collect --behavior=sac|scripted|random|policy --env.task=TASK [flags]

Data made in our envs: SAC replay buffers (convert them with lerobot-sodp-convert --format=flat), or a
LeRobotDataset of a behaviour's episodes.

The flags a collection needs:
  --behavior=sac|scripted|random|policy  who acts (policy: --policy.path=CHECKPOINT)
  --env.type=metaworld_state|adroit|pusht  the env (default metaworld_state; pusht: LeRobot's, with
                                   --env.obs_type=environment_state_agent_pos)
  --env.task=TASK                  metaworld_state: an MT50 task (reach-v3), a comma list, mt10 or mt50;
                                   adroit: door | hammer | pen
  --n_episodes=N                   episodes per task (scripted, random, policy)
  --sac.steps=N                    SAC env steps per task (sac)
  --sac.backend=sbx|sb3            SAC implementation (sac; sbx, JAX, is the faster on a CPU)
  --sac.train_freq=N --sac.gradient_steps=K  K gradient steps every N env steps (sac)
  --sac.checkpoint_every=N --resume=true     checkpoint every N env steps; continue a killed run (sac)
  --sac.eval_every=N               a deterministic learning-curve point every N env steps (sac)
  --root=DIR --repo_id=local/NAME  the dataset written (scripted, random, policy)
  --output_dir=DIR                 the replay buffers and SAC models (sac)
  --overwrite=true                 replace existing outputs
  --debug                          keep the traceback of a usage error

The env's own flags (--env.episode_length, ...):  lerobot-sodp-collect --env.type=metaworld_state --help
"""


@parser.wrap()
def _parse(cfg: CollectConfig) -> CollectConfig:
    return cfg


def sac_summary(cfg: CollectConfig, buffers: list[Path]) -> str:
    """One line: each task's replay buffer and SAC model file, and the flag that converts them."""
    files = []
    for path in buffers:
        model = path.parent / f"{path.stem}_sac.zip"
        files.append(f"{path.name} + {model.name}" if model.exists() else path.name)
    fmt = "dp3_zarr" if cfg.env.type == "adroit" else "flat"
    return (
        f"Wrote {len(buffers)} SAC replay buffer(s) of {cfg.sac.steps} steps each to {cfg.output_dir}: "
        f"{', '.join(files)} (next: lerobot-sodp-convert --format={fmt} --input=...)"
    )


def main() -> None:
    take_debug_flag(sys.argv)
    if help_requested(sys.argv):
        print_help(HELP, _parse)
    # draccus needs the choice type before any --env.* field: default it to metaworld_state.
    if not any(arg.startswith(("--env.type", "--config_path")) for arg in sys.argv[1:]):
        sys.argv.insert(1, "--env.type=metaworld_state")
    init_logging()
    with one_line_errors(PROG, config_errors=True):
        cfg = _parse()
    if cfg.behavior == "sac":
        limit_to_one_cpu_thread(cfg.sac.backend)
        with one_line_errors(PROG):  # a bad task or an existing output is the user's; a crash is not
            buffers = collect_sac(cfg)
        logger.info(sac_summary(cfg, buffers))
    else:
        with one_line_errors(PROG):
            root = collect_dataset(cfg)
        logger.info(dataset_summary(root, cfg.repo_id))


if __name__ == "__main__":
    main()
