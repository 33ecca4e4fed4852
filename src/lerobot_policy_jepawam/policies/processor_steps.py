"""The processor steps both policies run: the one split of frames t and t+δ, and the state clamp.

`observation_delta_indices = [0, δ]` gives every observation key a time axis in LeRobot 0.6.1. Every step after
batching, and the model, must see frame t alone: pi05's state tokenizer would write both rows into the prompt and its
relative-action step would subtract the wrong state. `SplitFutureFramesStep` therefore runs right after batching in
both pipelines: frame t stays under the dataset's keys and the target cameras' t+δ frames go to `<camera>.future`.
At deployment there is no time axis and the step does nothing.
"""

from dataclasses import dataclass
from typing import Any

import torch
from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.lerobot_types import EnvTransition, TransitionKey
from lerobot.processor import ObservationProcessorStep, ProcessorStep, ProcessorStepRegistry
from lerobot.utils.constants import OBS_IMAGE, OBS_PREFIX, OBS_STATE
from torch import Tensor

FUTURE_SUFFIX = ".future"


def future_key(camera: str) -> str:
    return camera + FUTURE_SUFFIX


class KeepsFeatures:
    """A processor step that changes values only, never a feature's key, type or shape."""

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


def split_future_frames(observation: dict[str, Any], cameras: list[str] | None) -> dict[str, Any]:
    """(B, 2, ...) observations -> frame t under the same keys, and frame t+δ of `cameras` (None: every camera)
    under `<camera>.future`; keys other than `observation.*` pass unchanged. Observations without a time axis,
    (B, 3, H, W) images, are returned unchanged."""
    # OBS_IMAGE prefixes both LeRobot's camera spellings: `observation.image` (MetaWorld) and `observation.images.*`.
    images = {k: v for k, v in observation.items() if k.startswith(OBS_IMAGE) and torch.is_tensor(v)}
    if not any(image.ndim == 5 for image in images.values()):
        return observation
    cameras = list(images) if cameras is None else cameras
    for camera in cameras:
        if camera not in observation:
            raise KeyError(f"camera `{camera}` is not in the batch (keys: {sorted(observation)}): name the dataset's "
                           "cameras in the policy's camera settings, or rename them with `--rename_map`")
    split = {}
    for key, value in observation.items():
        if not torch.is_tensor(value) or not key.startswith(OBS_PREFIX) or key.endswith(FUTURE_SUFFIX):
            split[key] = value
            continue
        if value.ndim < 2 or value.shape[1] != 2:
            raise ValueError(f"`{key}` has shape {tuple(value.shape)}, expected (B, 2, ...) frames t and t+δ as "
                             "`observation_delta_indices` = [0, δ] delivers them")
        split[key] = value[:, 0]
    for camera in cameras:
        split[future_key(camera)] = observation[camera][:, 1]
    return split


def stacked_frames(batch: dict[str, Tensor], cameras: list[str], future: bool = True) -> tuple[Tensor, Tensor | None]:
    """A split batch's `cameras` in order -> frames t (B, V, 3, H, W) and, with `future`, frames t+δ."""
    current = torch.stack([batch[camera] for camera in cameras], 1)
    return current, torch.stack([batch[future_key(camera)] for camera in cameras], 1) if future else None


@ProcessorStepRegistry.register(name="jepawam_split_future_frames")
@dataclass
class SplitFutureFramesStep(KeepsFeatures, ProcessorStep):
    """`split_future_frames` of the batch's observation, for the cameras of the policy's target."""

    camera_keys: list[str] | None = None

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        observation = transition.get(TransitionKey.OBSERVATION)
        if not observation:
            return transition
        return {**transition, TransitionKey.OBSERVATION: split_future_frames(observation, self.camera_keys)}

    def get_config(self) -> dict[str, Any]:
        return {"camera_keys": self.camera_keys}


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

