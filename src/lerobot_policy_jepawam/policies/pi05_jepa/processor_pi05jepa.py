"""Processor pipelines for pi05_jepa: pi05's, plus the split of frames t and t+δ right after batching
(`processor_steps.SplitFutureFramesStep`), which hands every later step exactly what plain pi05 sees, with the
target cameras' t+δ frames under `<camera>.future`, and the state clamp.
"""

from pathlib import Path
from typing import Any

import torch
from lerobot.policies.pi05.processor_pi05 import Pi05PrepareStateTokenizerProcessorStep
from lerobot.processor import (
    AbsoluteActionsProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStep,
    RelativeActionsProcessorStep,
    TokenizerProcessorStep,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)

from lerobot_policy_jepawam.data.statistics import pipeline_statistics
from lerobot_policy_jepawam.policies.pi05_jepa.configuration_pi05jepa import PI05JepaConfig
from lerobot_policy_jepawam.policies.processor_steps import ClampStateStep, SplitFutureFramesStep

Pipelines = tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]


def make_pi05_jepa_pre_post_processors(
    config: PI05JepaConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
    dataset_meta: Any | None = None,
) -> Pipelines:
    """pi05's pipeline (`make_pi05_pre_post_processors`, step for step) with the future-frame split after
    batching, the normalised state clamped to [-1, 1] and the tokenizer taken from `config.tokenizer_name`."""
    return _pipelines(config, pipeline_statistics(dataset_stats, dataset_meta), future_cameras=config.target_cameras)


def write_pi05_jepa_processors(directory: str | Path, config: PI05JepaConfig | None = None) -> Path:
    """Put pi05_jepa's processors into `directory`, a local copy of a pi05 checkpoint such as lerobot/pi05_base.

    lerobot-train takes the processors from `--policy.pretrained_path` (and only swaps in the dataset's
    normalisation stats), so pi05's would reach pi05_jepa without the future-frame split. Written without a
    dataset, the split keeps every camera's t+δ frame; the policy then reads its `target_camera_keys`."""
    preprocessor, postprocessor = _pipelines(config or PI05JepaConfig(), None, future_cameras=None)
    preprocessor.save_pretrained(directory)
    postprocessor.save_pretrained(directory)
    return Path(directory)


def _pipelines(config: PI05JepaConfig, dataset_stats: dict | None, future_cameras: list[str] | None) -> Pipelines:
    relative_step = RelativeActionsProcessorStep(
        enabled=config.use_relative_actions,
        exclude_joints=getattr(config, "relative_exclude_joints", []),
        action_names=getattr(config, "action_feature_names", None),
    )
    steps = make_default_policy_processor_steps(config, dataset_stats)
    input_steps: list[ProcessorStep] = [
        steps.rename_observations,
        steps.add_batch_dim,
        SplitFutureFramesStep(camera_keys=future_cameras),
        relative_step,
        steps.normalize,  # before the state tokenizer, which bins the normalised state
        ClampStateStep(),
        Pi05PrepareStateTokenizerProcessorStep(max_state_dim=config.max_state_dim),
        TokenizerProcessorStep(
            tokenizer_name=config.tokenizer_name,
            max_length=config.tokenizer_max_length,
            padding_side="right",
            padding="max_length",
        ),
        steps.to_device,
    ]
    output_steps: list[ProcessorStep] = [
        steps.unnormalize,
        AbsoluteActionsProcessorStep(enabled=config.use_relative_actions, relative_step=relative_step),
        steps.to_cpu,
    ]
    return make_policy_processor_pipelines(input_steps=input_steps, output_steps=output_steps)
