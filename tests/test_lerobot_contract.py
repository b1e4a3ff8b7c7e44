"""LeRobot's policy contract (`tests/policies/test_policies.py` of LeRobot, the cases that need no network),
asserted for `sodp` in our own words: what LeRobot's suite checks of every policy it lists."""

import inspect

from lerobot.configs import FeatureType
from lerobot.policies.factory import get_policy_class, make_policy_config
from lerobot.utils.feature_utils import dataset_to_policy_features

from lerobot_sodp.configuration_sodp import SODPConfig
from lerobot_sodp.modeling_sodp import SODPPolicy

# LeRobot's dummy dataset of that file: one square camera, a 6-d state and a 6-d action.
DUMMY_FEATURES = {
    "observation.images.laptop": {
        "dtype": "video",
        "shape": (84, 84, 3),
        "names": ["height", "width", "channels"],
    },
    "observation.state": {"dtype": "float32", "shape": (6,), "names": None},
    "action": {"dtype": "float32", "shape": (6,), "names": None},
}


def _config_from_features() -> SODPConfig:
    cfg = make_policy_config("sodp", device="cpu")
    features = dataset_to_policy_features(DUMMY_FEATURES)
    cfg.output_features = {k: ft for k, ft in features.items() if ft.type is FeatureType.ACTION}
    cfg.input_features = {k: ft for k, ft in features.items() if k not in cfg.output_features}
    return cfg


def test_policy_and_config_classes():
    """`issubclass(config class, annotation of __init__'s config)`: the annotation is the class itself."""
    policy_cls = get_policy_class("sodp")
    cfg = make_policy_config("sodp")
    assert policy_cls is SODPPolicy and policy_cls.name == "sodp"
    annotation = inspect.signature(policy_cls.__init__).parameters["config"].annotation
    assert annotation is SODPConfig
    assert issubclass(cfg.__class__, annotation)


def test_policy_defaults_build_from_a_dataset_with_a_camera():
    policy = get_policy_class("sodp")(_config_from_features())
    assert policy.observation_keys == ["observation.state"]
    assert policy.config.action_feature.shape == (6,)
