"""Wrong planner/env/dataset combinations are refused before any work, with a message naming both sides."""

import logging
import shutil
import tempfile
from pathlib import Path

import pytest
import torch
from helpers import make_config, make_state_dataset, run_cli
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.factory import make_policy

from lerobot_sodp.compat import check_planner_fits_dataset, check_planner_fits_env
from lerobot_sodp.config_loading import load_policy_config, stored_config
from lerobot_sodp.configuration_sodp import SODPConfig
from lerobot_sodp.constants import ACTION, OBS_POINTCLOUD, OBS_STATE
from lerobot_sodp.envs.adroit_config import AdroitEnvConfig
from lerobot_sodp.envs.metaworld_config import MetaworldStateEnvConfig
from lerobot_sodp.finetune.config import FinetuneConfig, FinetunePipelineConfig, PretrainDatasetConfig
from lerobot_sodp.modeling_sodp import SODPPolicy


def _pointcloud_planner_config() -> SODPConfig:
    return SODPConfig(
        device="cpu",
        input_features={
            OBS_STATE: PolicyFeature(type=FeatureType.STATE, shape=(24,)),
            OBS_POINTCLOUD: PolicyFeature(type=FeatureType.STATE, shape=(512, 3)),
        },
        output_features={ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(28,))},
    )


@pytest.fixture(scope="module")
def state_planner(tmp_path_factory):
    """A saved (untrained) 39-d state, 4-d action planner: the demo's shapes."""
    path = tmp_path_factory.mktemp("planner") / "pretrained_model"
    SODPPolicy(make_config()).save_pretrained(path)
    return path


def test_state_planner_on_adroit_names_every_mismatch_and_both_sides():
    with pytest.raises(ValueError) as exc:
        check_planner_fits_env(make_config(), AdroitEnvConfig(task="door"), "--policy.path=P")
    msg = str(exc.value)
    assert "--policy.path=P does not fit --env.type=adroit --env.task=door" in msg
    assert "observation.state: the planner needs (39,), got (24,)" in msg
    assert "action: the planner needs (4,), got (28,)" in msg
    assert "the env gives action (28,), observation.state (24,), observation.pointcloud (512, 3)" in msg


def test_pointcloud_planner_on_metaworld_state_is_refused_and_matching_pairs_pass():
    missing = r"observation.pointcloud: the planner needs \(512, 3\), which is missing"
    with pytest.raises(ValueError, match=missing):
        check_planner_fits_env(_pointcloud_planner_config(), MetaworldStateEnvConfig(task="reach-v3"), "X")
    check_planner_fits_env(make_config(), MetaworldStateEnvConfig(task="reach-v3"), "X")  # no error
    check_planner_fits_env(_pointcloud_planner_config(), AdroitEnvConfig(task="door"), "X")  # no error
    with pytest.raises(ValueError, match=r"action: the planner needs \(28,\), got \(24,\)"):
        check_planner_fits_env(_pointcloud_planner_config(), AdroitEnvConfig(task="pen"), "X")


def test_finetune_cli_refuses_a_state_planner_on_adroit_before_writing_anything(state_planner, tmp_path):
    out, tmp = tmp_path / "ft", tmp_path / "tmp"
    tmp.mkdir()
    res = run_cli(
        [
            "lerobot-sodp-finetune", f"--policy.path={state_planner}", "--env.type=adroit",
            "--env.task=door", "--policy.device=cpu", f"--output_dir={out}",
        ],
        env={"TMPDIR": str(tmp)},
    )  # fmt: skip
    assert res.returncode != 0
    assert f"--policy.path={state_planner} does not fit --env.type=adroit --env.task=door" in res.stderr
    assert "observation.state: the planner needs (39,), got (24,)" in res.stderr
    assert not out.exists()  # the corrected command is not refused for a leftover folder
    assert list(tmp.iterdir()) == []  # LeRobot's config loading leaves no temp JSON behind


def test_lerobot_eval_loading_path_refuses_an_other_action_width(state_planner):
    """lerobot-eval's make_policy puts the env's action feature into the checkpoint's config and loads."""
    cfg = PreTrainedConfig.from_pretrained(state_planner)
    cfg.pretrained_path = state_planner
    with pytest.raises(ValueError) as exc:
        make_policy(cfg, env_cfg=AdroitEnvConfig(task="door"))
    msg = str(exc.value)
    assert f"The planner at {state_planner} was trained on observation.state (39,), action (4,)" in msg
    assert "action: the planner needs (4,), got (28,)" in msg
    cfg = PreTrainedConfig.from_pretrained(state_planner)
    cfg.pretrained_path = state_planner
    policy = make_policy(cfg, env_cfg=MetaworldStateEnvConfig(task="reach-v3"))  # the env it fits loads
    assert policy.config.action_feature.shape == (4,)


def hub_cache_with(cache: Path, repo_id: str, checkpoint: Path, monkeypatch) -> None:
    """Make `checkpoint` the cached `main` of `repo_id` in a fresh HF cache (huggingface_hub's own layout:
    models--org--name/snapshots/<commit>/<files> and refs/main), which offline Hub loading reads."""
    import huggingface_hub.constants

    commit = "0123456789abcdef0123456789abcdef01234567"
    repo = cache / f"models--{repo_id.replace('/', '--')}"
    shutil.copytree(checkpoint, repo / "snapshots" / commit)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text(commit)
    monkeypatch.setenv("HF_HUB_CACHE", str(cache))
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(cache))  # read at import time


def test_lerobot_eval_loading_path_refuses_a_hub_planner_of_other_width(state_planner, tmp_path, monkeypatch):
    """As `lerobot-eval --policy.path=ORG/NAME` does, offline from the HF cache: the stored config.json is
    compared before the weights load (they would fail with a bare size-mismatch error)."""
    repo_id = "someone/metaworld-planner"
    hub_cache_with(tmp_path / "hub", repo_id, state_planner, monkeypatch)
    cfg = PreTrainedConfig.from_pretrained(repo_id)
    cfg.pretrained_path = Path(repo_id)  # what lerobot-eval's config sets
    with pytest.raises(ValueError) as exc:
        make_policy(cfg, env_cfg=AdroitEnvConfig(task="door"))
    msg = str(exc.value)
    assert f"The planner at {repo_id} was trained on observation.state (39,), action (4,)" in msg
    assert "action: the planner needs (4,), got (28,)" in msg
    cfg = PreTrainedConfig.from_pretrained(repo_id)
    cfg.pretrained_path = Path(repo_id)
    policy = make_policy(cfg, env_cfg=MetaworldStateEnvConfig(task="reach-v3"))  # the env it fits loads
    assert policy.config.action_feature.shape == (4,)
    # Nothing to read (not cached offline, not a repo id): no check here, LeRobot's loader reports it.
    assert stored_config("someone/not-cached") is None and stored_config("not a/repo/id") is None


def test_select_action_names_the_key_and_both_shapes():
    policy = SODPPolicy(make_config()).eval()
    wrong = r"'observation.state' has shape \(24,\) per env; .* trained on \(39,\)"
    with pytest.raises(ValueError, match=wrong):
        policy.select_action({OBS_STATE: torch.zeros(2, 24)})
    with pytest.raises(KeyError, match=r"no 'observation.state' \(39,\)"):
        policy.select_action({"observation.environment_state": torch.zeros(2, 39)})
    assert policy.select_action({OBS_STATE: torch.zeros(2, 39)}).shape == (2, 4)


def test_pretrain_dataset_with_other_features_is_refused_at_validation(state_planner, tmp_path):
    data = make_state_dataset(tmp_path / "data", n_episodes=1, length=20, obs_dim=24, act_dim=4)
    policy = PreTrainedConfig.from_pretrained(state_planner)
    policy.pretrained_path = state_planner
    cfg = FinetunePipelineConfig(
        env=MetaworldStateEnvConfig(task="reach-v3"),
        policy=policy,
        finetune=FinetuneConfig(
            reg="pretrain", pretrain_dataset=PretrainDatasetConfig(repo_id="local/test", root=str(data))
        ),
        output_dir=tmp_path / "out",
    )
    with pytest.raises(ValueError) as exc:
        cfg.validate()
    msg = str(exc.value)
    assert f"--finetune.pretrain_dataset.root={data} does not fit the planner" in msg
    assert "observation.state: the planner needs (39,), got (24,)" in msg
    assert not (tmp_path / "out").exists()


def test_dataset_features_check_ignores_cameras_and_names_missing_keys():
    features = {
        "observation.images.top": {"dtype": "video", "shape": (84, 84, 3)},
        OBS_STATE: {"dtype": "float32", "shape": (39,)},
        ACTION: {"dtype": "float32", "shape": (4,)},
    }
    check_planner_fits_dataset(make_config(), features, "D")  # no error
    with pytest.raises(ValueError, match=r"action: the planner needs \(4,\), which is missing"):
        check_planner_fits_dataset(make_config(), {OBS_STATE: features[OBS_STATE]}, "D")


def test_cameras_only_is_refused_and_cameras_beside_a_state_are_ignored_with_a_warning(caplog):
    camera = PolicyFeature(type=FeatureType.VISUAL, shape=(3, 84, 84))
    action = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(4,))}
    only_images = SODPConfig(
        device="cpu", input_features={"observation.images.top": camera}, output_features=action
    )
    with pytest.raises(ValueError, match="camera images are not an SODP input"):
        SODPPolicy(only_images)
    both = SODPConfig(
        device="cpu",
        input_features={"observation.images.top": camera, OBS_STATE: PolicyFeature(FeatureType.STATE, (39,))},
        output_features=action,
    )
    with caplog.at_level(logging.WARNING):
        SODPPolicy(both)
    assert "SODP does not read camera images: ['observation.images.top'] are ignored" in caplog.text
    assert "conditions on ['observation.state']" in caplog.text


@pytest.mark.parametrize(
    ("task", "message"),
    [
        ("reach-v9", "Unknown Meta-World task 'reach-v9'; did you mean 'reach-v3'?"),
        ("mt10", "--finetune.n_envs=8 must be >= the number of tasks (10: ['reach-v3', 'push-v3',"),
        ("reach-v3,push-v3,reach-v3", "--env.task names a task more than once"),
    ],
)
def test_finetune_task_names_are_checked_at_validation(state_planner, tmp_path, task, message):
    policy = PreTrainedConfig.from_pretrained(state_planner)
    policy.pretrained_path = state_planner
    cfg = FinetunePipelineConfig(
        env=MetaworldStateEnvConfig(task=task), policy=policy, output_dir=tmp_path / "out"
    )
    with pytest.raises(ValueError) as exc:
        cfg.validate()
    assert message in str(exc.value)
    assert not (tmp_path / "out").exists()


def test_config_and_policy_loading_leave_no_temp_files(state_planner, tmp_path, monkeypatch):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    PreTrainedConfig.from_pretrained(state_planner)
    assert len(list(tmp_path.glob("*.json"))) == 1  # LeRobot's own loader leaks one
    for leaked in tmp_path.glob("*.json"):
        leaked.unlink()
    assert load_policy_config(state_planner, ["--device=cpu"]).device == "cpu"
    SODPPolicy.from_pretrained(state_planner)
    assert list(tmp_path.iterdir()) == []
