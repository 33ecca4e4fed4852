"""The policy's camera views out of a preprocessed LeRobot batch, in `camera_keys` order: frame t under each camera's
key and, in training, frame t+δ under `<camera>.future` (`processor_steps.SplitFutureFramesStep`). What the policy
encodes and what `jepawam-cache` caches, checked once here.

A view of another size than the policy was trained on, at the same aspect ratio, is resized to the trained size
as the encoder resizes every frame (`vjepa.resize`), and the log says so once: a policy trained on a fast 128-px
render then runs on LeRobot's stock 480-px MetaWorld env as well, though at lower success (docs/metaworld.md)."""

import logging
from functools import cache

import torch
from torch import Tensor

from lerobot_policy_jepawam.models.vjepa import resize
from lerobot_policy_jepawam.policies.jepa_wam.configuration_jepawam import JepaWamConfig
from lerobot_policy_jepawam.policies.processor_steps import future_key

logger = logging.getLogger(__name__)


@cache
def _log_resize(key: str, size: tuple[int, int], trained: tuple[int, int]) -> None:
    logger.warning("`%s` arrives at %dx%d, the policy was trained on %dx%d frames: each is resized to that; a render "
                   "unlike the one trained on can cost success.", key, *size, *trained)


def camera_frames(config: JepaWamConfig, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor | None]:
    """Stack `camera_keys` in order -> current (B, V, 3, H, W) and, where the batch has them, the future views."""
    current, future = [], []
    for key in config.camera_keys:
        if key not in batch:
            cams = sorted(k for k in batch if k.startswith("observation.image"))
            raise KeyError(f"camera `{key}` is missing from the batch (cameras present: {cams}); the policy "
                           "was configured with `camera_keys` in this order — rename the input with "
                           "`--rename_map` or retrain with other `camera_keys`.")
        current.append(_view(config, key, batch[key]))
        if future_key(key) in batch:
            future.append(_view(config, key, batch[future_key(key)]))
    return torch.stack(current, 1), (torch.stack(future, 1) if future else None)


def _view(config: JepaWamConfig, key: str, img: Tensor) -> Tensor:
    """One camera's (B, 3, H, W) frames, checked, at the size the policy was trained on."""
    channels, *trained = config.input_features[key].shape
    size = tuple(img.shape[-2:])
    same_aspect = size[0] * trained[1] == size[1] * trained[0]
    if not torch.is_floating_point(img) or img.ndim != 4 or img.shape[1] != channels or not same_aspect:
        raise ValueError(f"`{key}` must be float images in [0, 1] shaped (B, {channels}, H, W) (channels first) at "
                         f"the policy's aspect ratio, H:W = {trained[0]}:{trained[1]} (trained on "
                         f"{trained[0]}x{trained[1]}), got {img.dtype} {tuple(img.shape)}")
    if size != tuple(trained):
        _log_resize(key, size, tuple(trained))
        img = resize(img, tuple(trained))
    return img
