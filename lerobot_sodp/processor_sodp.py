"""Pre/post-processors for SODP: LeRobot's default steps, names kept (lerobot-eval overrides them by name).

The one SODP-specific choice: `observation.pointcloud` is left out of the normaliser unless
`normalize_pointcloud=True`. Point clouds are world-frame xyz cropped to a workspace box, fed raw as in DP3;
LeRobot would otherwise min-max them per coordinate as a STATE feature.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import NormalizerProcessorStep, PolicyAction, PolicyProcessorPipeline
from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines

from lerobot_sodp.configuration_sodp import SODPConfig
from lerobot_sodp.constants import OBS_POINTCLOUD


def normalized_features(config: SODPConfig) -> dict:
    feats = {**config.input_features, **config.output_features}
    if not config.normalize_pointcloud:
        feats.pop(OBS_POINTCLOUD, None)
    return feats


def make_sodp_pre_post_processors(
    config: SODPConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    steps = make_default_policy_processor_steps(config, dataset_stats)
    normalize = NormalizerProcessorStep(
        features=normalized_features(config), norm_map=config.normalization_mapping, stats=dataset_stats
    )
    return make_policy_processor_pipelines(
        input_steps=[steps.rename_observations, steps.add_batch_dim, steps.to_device, normalize],
        output_steps=[steps.unnormalize, steps.to_cpu],
    )
