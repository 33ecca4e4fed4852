"""Processor pipelines for JEPA-WAM: LeRobot's default steps with frames t and t+δ split right after batching
(`SplitFutureFramesStep`), q01/q99 normalisation, then the state clamped to [-1, 1] (`ClampStateStep`), as the
authors do.

The q01/q99 are the quantiles of all of the dataset's frames (`dataset_statistics`), not LeRobot 0.6.1's
per-episode averages. Images pass through unnormalised (the encoder resizes them to 384 px and applies
ImageNet statistics), and the instruction stays a string: the policy tokenizes it with the Qwen tokenizer
it saves beside its weights, so a checkpoint directory alone restores it.
"""

from typing import Any

import torch
from lerobot.processor import (
    PolicyAction,
    PolicyProcessorPipeline,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)

from lerobot_policy_jepawam.data.statistics import pipeline_statistics
from lerobot_policy_jepawam.policies.jepa_wam.configuration_jepawam import JepaWamConfig
from lerobot_policy_jepawam.policies.processor_steps import ClampStateStep, SplitFutureFramesStep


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
        input_steps=[steps.rename_observations, steps.add_batch_dim,
                     SplitFutureFramesStep(camera_keys=list(config.camera_keys)), steps.to_device, steps.normalize,
                     ClampStateStep()],
        output_steps=[steps.unnormalize, steps.to_cpu],
    )
