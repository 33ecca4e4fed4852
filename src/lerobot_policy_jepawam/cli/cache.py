"""`jepawam-cache`: build the frozen-feature cache (`feature_cache.py`) that a training run will read.

    jepawam-cache --policy.type=jepa_wam <the training run's --policy.* flags> --dataset.repo_id=... --cache_dir=DIR
    jepawam-cache --policy.path=CHECKPOINT --dataset.repo_id=... --cache_dir=DIR

The frames come through LeRobot's loader and delta-timestamp clamp and the policy's own preprocessor, and the
encoder is the exact one the policy trains with, so the cached features are the ones training would compute.
"""

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import torch
from lerobot.configs import parser
from lerobot.configs.default import DatasetConfig
from lerobot.configs.policies import PreTrainedConfig

from lerobot_policy_jepawam.cli.common import parse
from lerobot_policy_jepawam.data.feature_cache import CachePlan, build
from lerobot_policy_jepawam.policies.processor_steps import stacked_frames

# Named, not written inline: draccus takes `--help` text from a field's comment only where its annotation has no quotes.
FeatureDtype = Literal["float16", "bfloat16"]  # feature_cache.DTYPES


def frame_batches(dataset, preprocessor, plan: CachePlan, batch_size: int, num_workers: int):
    """frames(lo, hi) for `build`: LeRobot's loader and clamp, then the policy's own preprocessor, which splits
    frames t and t+δ (`processor_steps.SplitFutureFramesStep`)."""
    from torch.utils.data import DataLoader, Subset

    def frames(lo: int, hi: int):
        loader = DataLoader(Subset(dataset, range(lo, hi)), batch_size=batch_size, num_workers=num_workers)
        for batch in loader:
            for key in dataset.meta.camera_keys:
                if batch[key].dtype == torch.uint8:  # as lerobot-train converts them
                    batch[key] = batch[key].to(torch.float32) / 255.0
            index = batch["index"].clone()
            yield index, *stacked_frames(preprocessor(batch), plan.camera_keys, "target" in plan.contents)

    return frames


@dataclass
class CacheConfig:
    """Encode a LeRobotDataset's frames once with a policy's frozen V-JEPA. The policy is the training run's:
    `--policy.type=jepa_wam|pi05_jepa` with its `--policy.*` flags, or `--policy.path=CHECKPOINT`."""

    dataset: DatasetConfig
    cache_dir: Path  # where the features go; train with --policy.feature_cache=<it>
    policy: PreTrainedConfig | None = None
    dtype: FeatureDtype = "float16"  # of the stored features
    shard_size: int = 1024  # frames per file
    batch_size: int = 16  # frames per encoder batch
    num_workers: int = 2  # the DataLoader's
    device: str | None = None  # default: the policy's device

    def __post_init__(self):
        policy_path = parser.get_path_arg("policy")
        if policy_path:
            overrides = parser.get_cli_overrides("policy") or []
            self.policy = PreTrainedConfig.from_pretrained(policy_path, cli_overrides=overrides)
            self.policy.pretrained_path = Path(policy_path)
        if self.policy is None or self.policy.type not in ("jepa_wam", "pi05_jepa"):
            raise ValueError("pass `--policy.path=CHECKPOINT` or `--policy.type=jepa_wam|pi05_jepa` with the "
                             "flags the training run will use (cameras, V-JEPA preset and checkpoint, δ)")

    @classmethod
    def __get_path_fields__(cls) -> list[str]:
        return ["policy"]


def cache(cfg: CacheConfig) -> None:
    from lerobot.configs.types import FeatureType
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.utils.feature_utils import dataset_to_policy_features
    from lerobot.utils.utils import init_logging

    init_logging()
    policy_cfg = cfg.policy
    meta = LeRobotDatasetMetadata(cfg.dataset.repo_id, root=cfg.dataset.root, revision=cfg.dataset.revision)
    if not policy_cfg.input_features:
        features = dataset_to_policy_features(meta.features)
        policy_cfg.output_features = {k: f for k, f in features.items() if f.type is FeatureType.ACTION}
        policy_cfg.input_features = {k: f for k, f in features.items() if k not in policy_cfg.output_features}
    policy_cfg.validate_features()
    plan = policy_cfg.cache_plan()
    dataset = LeRobotDataset(cfg.dataset.repo_id, root=cfg.dataset.root, revision=cfg.dataset.revision,
                             delta_timestamps=plan.delta_timestamps(meta), video_backend=cfg.dataset.video_backend,
                             return_uint8=True)
    device = policy_cfg.device = cfg.device or policy_cfg.device or "cpu"
    preprocessor, _ = make_pre_post_processors(
        policy_cfg, pretrained_path=policy_cfg.pretrained_path, dataset_stats=meta.stats,
        preprocessor_overrides={"device_processor": {"device": device}})
    frames = frame_batches(dataset, preprocessor, plan, cfg.batch_size, cfg.num_workers)
    build(cfg.cache_dir, plan.describe(meta), plan.encoder, frames, shard_size=cfg.shard_size, dtype=cfg.dtype,
          device=device)
    print(f"feature cache ready: {cfg.cache_dir}; train with --policy.feature_cache={cfg.cache_dir}")


def main() -> None:
    cache(parse(CacheConfig))
