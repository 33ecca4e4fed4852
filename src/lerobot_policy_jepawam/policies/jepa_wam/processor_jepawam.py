"""Processor pipelines for JEPA-WAM: LeRobot's default steps with q01/q99 normalisation, then the state
clamped to [-1, 1] (`ClampStateStep`), as the authors do.

The q01/q99 are the quantiles of all of the dataset's frames (`dataset_statistics`), not LeRobot 0.6.1's
per-episode averages. Images pass through unnormalised (the encoder resizes them to 384 px and applies
ImageNet statistics), and the instruction stays a string: the policy tokenizes it with the Qwen tokenizer
it saves beside its weights, so a checkpoint directory alone restores it.
"""

from dataclasses import dataclass
from typing import Any

import torch
from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.processor import (
    ObservationProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStepRegistry,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)
from lerobot.utils.constants import OBS_STATE

from lerobot_policy_jepawam.data.statistics import pipeline_statistics
from lerobot_policy_jepawam.policies.jepa_wam.configuration_jepawam import JepaWamConfig


class KeepsFeatures:
    """A processor step that changes values only, never a feature's key, type or shape."""

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


@ProcessorStepRegistry.register(name="jepa_wam_clamp_state")
@dataclass
class ClampStateStep(KeepsFeatures, ObservationProcessorStep):
    """Clamps the normalised `observation.state` to [-1, 1]: the policy never sees a state outside the range
    its statistics cover (the authors' `np.clip(normalised_state, -1, 1)`). A documented clamp: the global
    q01/q99 put about 2 % of a dimension's frames beyond it, by construction."""

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        if OBS_STATE in observation:
            observation[OBS_STATE] = observation[OBS_STATE].clamp(-1.0, 1.0)
        return observation


def make_jepa_wam_pre_post_processors(
    config: JepaWamConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
    dataset_meta: Any | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    steps = make_default_policy_processor_steps(config, pipeline_statistics(dataset_stats, dataset_meta))
    return make_policy_processor_pipelines(
        input_steps=[steps.rename_observations, steps.add_batch_dim, steps.to_device, steps.normalize,
                     ClampStateStep()],
        output_steps=[steps.unnormalize, steps.to_cpu],
    )
