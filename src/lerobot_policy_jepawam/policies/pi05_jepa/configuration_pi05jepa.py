"""Configuration of pi05_jepa: π0.5 with JEPA-WAM's world-model loss (paper §3.4, appendix A.4/A.5).

π0.5 unchanged, plus 64 learnable future tokens at the end of the VLM prefix whose hidden states are
aligned with a frozen V-JEPA 2.1 ViT-g/16 target of (O_t, O_{t+δ}). Everything pi05 reads keeps pi05's
meaning, so `--policy.pretrained_path=lerobot/pi05_base` fills every pi05 weight.
"""

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.pi05.configuration_pi05 import PI05Config

from lerobot_policy_jepawam.compat import config_keys, delta_queries
from lerobot_policy_jepawam.models.vjepa import VJEPA_PRESETS

if TYPE_CHECKING:
    from lerobot_policy_jepawam.data.feature_cache import CachePlan

PALIGEMMA_TOKENIZER = "google/paligemma-3b-pt-224"


@PreTrainedConfig.register_subclass("pi05_jepa")
@dataclass
@config_keys.reads_tiny_backbones
class PI05JepaConfig(PI05Config):
    num_future_tokens: int = 64  # a square number: the tokens are read out as a √n x √n map
    future_token_std: float = 0.02
    future_offset: int = 31  # δ in frames; LeRobot clamps t+δ to the episode's last frame
    # Cameras whose (t, t+δ) pair forms the target, in this order. None = the first image feature only, as
    # the authors (their LeRobot feature `image`); the paper does not say.
    target_camera_keys: list[str] | None = None

    # Frozen teacher for the target: V-JEPA 2.1 ViT-g/16 at 384 px (`vjepa.OFFICIAL_CHECKPOINTS["vit_giant"]`).
    # None keeps it random (with a warning): only for tests and timing.
    vjepa_teacher_preset: str = "vit_giant"
    vjepa_teacher_checkpoint: str | None = None
    vjepa_allow_pickle: bool = False

    # A `jepawam-cache` directory of the teacher's targets for the training dataset; unset runs the teacher.
    feature_cache: str | None = None
    # A JSON-lines file lerobot-train appends each optimizer step's losses to (rank 0's batch), a line a step:
    # {"step": N, "loss": ..., and each term `forward` logs}; unset writes nothing. Saved with the config, so a
    # resumed run appends to it: a step written twice counts by its last line.
    loss_log: str | None = None

    # L = L_flow + λ(step) L_wm, λ rising linearly from 0 to `wm_loss_weight` over `wm_warmup_steps` optimizer steps.
    wm_loss_weight: float = 0.1
    wm_warmup_steps: int = 1_000

    # pi05's processor hard-codes this (gated) tokenizer; a local directory works offline.
    tokenizer_name: str = PALIGEMMA_TOKENIZER

    def __post_init__(self):
        super().__post_init__()
        delta_queries.install()  # made before the dataset: this run's action chunks come from their column
        if self.vjepa_teacher_preset not in VJEPA_PRESETS:
            raise ValueError(f"`vjepa_teacher_preset` must be one of {sorted(VJEPA_PRESETS)}, "
                             f"got {self.vjepa_teacher_preset!r}")
        if math.isqrt(self.num_future_tokens) ** 2 != self.num_future_tokens:
            raise ValueError(f"`num_future_tokens` must be a square number (64 = 8x8), got {self.num_future_tokens}")
        if self.future_offset < 1:
            raise ValueError(f"`future_offset` (δ) must be a positive number of frames, got {self.future_offset}")
        if self.wm_warmup_steps < 0 or self.wm_loss_weight < 0:
            raise ValueError("`wm_loss_weight` and `wm_warmup_steps` must not be negative")

    def validate_features(self) -> None:
        super().validate_features()
        cameras = self._real_cameras()
        missing = [key for key in self.target_cameras if key not in cameras]
        if missing or not self.target_cameras:
            raise ValueError(f"`target_camera_keys` {self.target_camera_keys} must name image features of the "
                             f"policy (cameras: {cameras}); set `--policy.target_camera_keys='[\"<camera key>\"]'`")

    def _real_cameras(self) -> list[str]:
        return [key for key in self.image_features if ".empty_camera_" not in key]

    @property
    def target_cameras(self) -> list[str]:
        if self.target_camera_keys is not None:
            return list(self.target_camera_keys)
        return self._real_cameras()[:1]

    @property
    def future_grid(self) -> int:
        return math.isqrt(self.num_future_tokens)

    def cache_plan(self) -> "CachePlan":
        """What `jepawam-cache` stores for this policy: the ViT-g target of `target_cameras` alone (pi05 encodes its
        own images)."""
        from lerobot_policy_jepawam.data.feature_cache import CachePlan
        from lerobot_policy_jepawam.models.vjepa import build_encoder, load_pretrained

        if not self.vjepa_teacher_checkpoint:
            raise ValueError("`--policy.vjepa_teacher_checkpoint` is unset: a random teacher is drawn anew by every "
                             "policy, so targets cached from one could never be used")
        encoder = build_encoder(self.vjepa_teacher_preset)
        load_pretrained(encoder, self.vjepa_teacher_checkpoint, self.vjepa_allow_pickle,
                        setting="vjepa_teacher_checkpoint")
        return CachePlan(encoder, self.target_cameras, ("target",), self.future_offset)

    @property
    def observation_delta_indices(self) -> list[int] | None:
        # LeRobot 0.6.1 applies one list to every observation key; the pi05_jepa processor keeps only the
        # target cameras' t+δ frame and hands pi05 the rest at t. A feature cache holds the targets already.
        return None if self.feature_cache else [0, self.future_offset]
