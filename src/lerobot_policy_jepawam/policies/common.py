"""What jepa_wam and pi05_jepa do alike around their models: LeRobot's training plumbing and the feature cache."""

import json
from collections.abc import Callable
from pathlib import Path

import torch.distributed as dist
from huggingface_hub import ModelCard
from torch import Tensor

from lerobot_policy_jepawam.compat.process_group_exit import hold_process_group_until_exit
from lerobot_policy_jepawam.data import camera_reads
from lerobot_policy_jepawam.data.feature_cache import FeatureCache, describe
from lerobot_policy_jepawam.data.statistics import use_global_statistics
from lerobot_policy_jepawam.models.representation import warn_if_offset_exceeds_episodes
from lerobot_policy_jepawam.models.vjepa import VJEPAEncoder
from lerobot_policy_jepawam.policies.model_card import model_card


class JepaPolicyMixin:
    """For a `PreTrainedPolicy` whose config has `future_offset`, `feature_cache` and `loss_log`, that registers a
    `train_step` buffer (the optimizer steps taken, saved with the weights) and whose `forward` returns through
    `logged`."""

    def init_policy(self, config, dataset_meta, world_model: bool = True, cameras_from_cache: bool = False) -> None:
        """Before the model is built. `world_model`: whether training reads frames t+δ. `cameras_from_cache`: whether
        training reads no camera frame at all, every feature it needs of them coming from `config.feature_cache`; the
        DataLoader workers of the dataset whose `dataset_meta` this is then decode none (`camera_reads`)."""
        config.validate_features()
        hold_process_group_until_exit()  # else a gloo run may hang on exit
        self.config = config
        self._dataset_meta = dataset_meta
        self._feature_cache: FeatureCache | None = None  # opened on the first training batch that needs it
        self._step_losses: dict = {}  # the last forward's, which `update` appends to `config.loss_log`
        if dataset_meta is not None:  # lerobot-train builds the processors from `dataset_meta.stats` next
            use_global_statistics(dataset_meta)
            if world_model:
                warn_if_offset_exceeds_episodes(config.future_offset, dataset_meta)
            if cameras_from_cache:  # lerobot-train's `dataset.meta`, which it pickles into the workers after this
                camera_reads.read_no_cameras(dataset_meta)

    def update(self) -> None:
        """Called by lerobot-train after every optimizer step, right after that step's `forward`."""
        self.train_step += 1
        # Rank 0's batch alone: every rank steps, and the file must get one line a step.
        if self._step_losses and not (dist.is_initialized() and dist.get_rank() > 0):
            path = Path(self.config.loss_log)
            path.parent.mkdir(parents=True, exist_ok=True)
            with path.open("a") as record:
                record.write(json.dumps({"step": int(self.train_step), **self._step_losses}) + "\n")

    def logged(self, loss: Tensor, logs: dict) -> tuple[Tensor, dict]:
        """`forward`'s return, its losses kept for `update` where `config.loss_log` is set."""
        if self.config.loss_log:
            self._step_losses = {"loss": loss.mean().item(), **logs}
        return loss, logs

    def cached_features(self, batch: dict, contents: tuple[str, ...], encoder: Callable[[], VJEPAEncoder],
                        camera_keys: list[str], transition_target: str = "joint") -> dict[str, Tensor]:
        """Each of `contents` for the batch's frames from `config.feature_cache`, which the first call opens and
        checks against `encoder()`."""
        if "index" not in batch:
            raise KeyError("`feature_cache` looks frames up by the dataset's global `index`, which this batch lacks: "
                           "train on the LeRobotDataset the cache was built from, or unset `--policy.feature_cache`")
        if self._feature_cache is None:
            self._feature_cache = FeatureCache(self.config.feature_cache)
            self._feature_cache.check(describe(encoder(), camera_keys, self.config.future_offset, contents,
                                               self._dataset_meta, transition_target=transition_target))
        device = self.train_step.device
        return {content: self._feature_cache.lookup(content, batch["index"], device) for content in contents}

    def generate_model_card(self, *args, **kwargs) -> ModelCard:
        return model_card(self, *args, **kwargs)
