"""Processor pipelines for pi05_jepa: pi05's, plus one step that takes the t+δ frame out of the batch.

`observation_delta_indices = [0, δ]` gives every observation key a time axis in LeRobot 0.6.1. pi05's
steps assume one frame: its state tokenizer would write both rows into the prompt and its relative-action
step would subtract the wrong state. `Pi05JepaSplitFutureFrameStep` therefore runs right after batching
and hands every later step exactly what plain pi05 sees, with the target cameras' t+δ frames under
`<camera>.future`. At deployment there is no time axis and the step does nothing.
"""

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from lerobot.lerobot_types import EnvTransition, TransitionKey
from lerobot.policies.pi05.processor_pi05 import Pi05PrepareStateTokenizerProcessorStep
from lerobot.processor import (
    AbsoluteActionsProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStep,
    ProcessorStepRegistry,
    RelativeActionsProcessorStep,
    TokenizerProcessorStep,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)
from lerobot.utils.constants import OBS_IMAGES

from lerobot_policy_jepawam.data.statistics import pipeline_statistics
from lerobot_policy_jepawam.policies.jepa_wam.processor_jepawam import ClampStateStep, KeepsFeatures
from lerobot_policy_jepawam.policies.pi05_jepa.configuration_pi05jepa import PI05JepaConfig

FUTURE_SUFFIX = ".future"


def future_key(camera: str) -> str:
    return camera + FUTURE_SUFFIX


@ProcessorStepRegistry.register(name="pi05_jepa_split_future_frame")
@dataclass
class Pi05JepaSplitFutureFrameStep(KeepsFeatures, ProcessorStep):
    """(B, 2, ...) observations -> frame t under the same keys, and frame t+δ of `camera_keys` (None: every
    camera) under `<camera>.future`. Batches without a time axis (B, 3, H, W) pass unchanged."""

    camera_keys: list[str] | None = None

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        observation = transition.get(TransitionKey.OBSERVATION)
        images = {k: v for k, v in (observation or {}).items() if k.startswith(OBS_IMAGES) and torch.is_tensor(v)}
        if not any(image.ndim == 5 for image in images.values()):
            return transition
        cameras = list(images) if self.camera_keys is None else self.camera_keys
        for camera in cameras:
            if camera not in observation:
                raise KeyError(f"target camera `{camera}` is not in the batch (observation keys: "
                               f"{sorted(observation)}); set `--policy.target_camera_keys` to cameras it has")
        split = {}
        for key, value in observation.items():
            if not torch.is_tensor(value):
                split[key] = value
                continue
            if value.ndim < 2 or value.shape[1] != 2:
                raise ValueError(f"`{key}` has shape {tuple(value.shape)}, expected (B, 2, ...) frames t and t+δ "
                                 "as `observation_delta_indices` = [0, δ] delivers them")
            split[key] = value[:, 0]
        for camera in cameras:
            split[future_key(camera)] = observation[camera][:, 1]
        return {**transition, TransitionKey.OBSERVATION: split}

    def get_config(self) -> dict[str, Any]:
        return {"camera_keys": self.camera_keys}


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
        Pi05JepaSplitFutureFrameStep(camera_keys=future_cameras),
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
