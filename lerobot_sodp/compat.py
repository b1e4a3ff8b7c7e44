"""Does a planner fit an env or a dataset? Checked from configs, before any env, file or weight is touched.

A planner pre-trained on Meta-World's 39-d state and run on Adroit (24-d hand joints, 28-d action) would fail
deep in its first forward pass with a bare tensor-size error, after envs were started and files written.
These checks compare the planner's input and action features with what the other side provides and name
both sides in one message.
"""

from __future__ import annotations

from collections.abc import Mapping

from lerobot.configs import PolicyFeature

from lerobot_sodp.constants import ACTION, OBS_POINTCLOUD


def _shape(feature: PolicyFeature | Mapping) -> tuple[int, ...]:
    shape = feature.shape if isinstance(feature, PolicyFeature) else feature["shape"]
    return tuple(int(d) for d in shape)


def describe(features: Mapping[str, PolicyFeature | Mapping]) -> str:
    """`key (shape)` for each feature, as the messages list them."""
    return ", ".join(f"{key} {_shape(ft)}" for key, ft in features.items()) or "no features"


def feature_mismatches(
    wanted: Mapping[str, PolicyFeature | Mapping], given: Mapping[str, PolicyFeature | Mapping]
) -> list[str]:
    """What of `wanted` (a planner's inputs and action) `given` lacks or has in another shape."""
    out = []
    for key, ft in wanted.items():
        if key not in given:
            out.append(f"{key}: the planner needs {_shape(ft)}, which is missing")
        elif _shape(given[key]) != _shape(ft):
            out.append(f"{key}: the planner needs {_shape(ft)}, got {_shape(given[key])}")
    return out


def planner_features(policy_cfg) -> dict[str, PolicyFeature]:
    """The features a SODP planner consumes (its state and point-cloud inputs) and produces (its action)."""
    keys = [*policy_cfg.state_input_keys]
    if policy_cfg.pointcloud_feature is not None:
        keys.append(OBS_POINTCLOUD)
    features = {key: policy_cfg.input_features[key] for key in keys}
    features[ACTION] = policy_cfg.action_feature
    return features


def env_features(env_cfg) -> dict[str, PolicyFeature]:
    """An env config's observations and action under the policy's key names (LeRobot's mapping)."""
    from lerobot.envs.utils import env_to_policy_features

    return env_to_policy_features(env_cfg)


def check_planner_fits_env(
    policy_cfg, env_cfg, planner: str, wanted: Mapping[str, PolicyFeature] | None = None
) -> None:
    """ValueError naming both sides when the env lacks an input of the planner or has other widths.
    `wanted`: the policy's inputs and action (None: an SODP planner's, `planner_features`)."""
    given = env_features(env_cfg)
    wanted = planner_features(policy_cfg) if wanted is None else wanted
    problems = feature_mismatches(wanted, given)
    if problems:
        task = getattr(env_cfg, "task", None)
        env = f"--env.type={env_cfg.type}" + (f" --env.task={task}" if task else "")
        raise ValueError(
            f"The planner {planner} does not fit {env}: " + "; ".join(problems) + ". "
            f"The planner takes {describe(wanted)}; the env gives {describe(given)}. "
            "Fine-tune or evaluate a planner pre-trained on this env's observations and actions."
        )


def check_planner_fits_dataset(
    policy_cfg,
    dataset_features: Mapping[str, Mapping],
    dataset: str,
    wanted: Mapping[str, PolicyFeature] | None = None,
) -> None:
    """ValueError naming both sides when a dataset's features differ from what the planner consumes.
    `wanted`: as `check_planner_fits_env`'s."""
    wanted = planner_features(policy_cfg) if wanted is None else wanted
    given = {k: ft for k, ft in dataset_features.items() if ft.get("dtype") not in ("image", "video")}
    problems = feature_mismatches(wanted, given)
    if problems:
        raise ValueError(
            f"The dataset {dataset} does not fit the planner: " + "; ".join(problems) + ". "
            f"The planner takes {describe(wanted)}; the dataset has {describe(given)}."
        )
