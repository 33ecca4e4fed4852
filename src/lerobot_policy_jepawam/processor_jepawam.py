"""Processor pipelines for JEPA-WAM: LeRobot's default steps with q01/q99 normalisation.

Images pass through unnormalised (the encoder resizes them to 384 px and applies ImageNet statistics),
and the instruction stays a string: the policy tokenizes it with the Qwen tokenizer it saves beside its
weights, so a checkpoint directory alone restores it.
"""

from typing import Any

import torch
from lerobot.processor import (
    PolicyAction,
    PolicyProcessorPipeline,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)

from .configuration_jepawam import JepaWamConfig


def make_jepa_wam_pre_post_processors(
    config: JepaWamConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    steps = make_default_policy_processor_steps(config, dataset_stats)
    return make_policy_processor_pipelines(
        input_steps=[steps.rename_observations, steps.add_batch_dim, steps.to_device, steps.normalize],
        output_steps=[steps.unnormalize, steps.to_cpu],
    )
