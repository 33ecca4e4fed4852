"""Configuration of JEPA-WAM ("Latent World Action Models in V-JEPA space", AAAI-27).

Defaults are the paper's LIBERO setting (appendix A-B). Where the authors' public release differs, a
preset or a field documents it: `--policy.preset=libero_release` is their H=20 open-loop chunk,
`--policy.preset=robotwin` the paper's RoboTwin 2.0 setting.
"""

import functools
from dataclasses import dataclass, field, fields
from typing import TYPE_CHECKING

from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import FeatureType, NormalizationMode
from lerobot.optim.optimizers import AdamWConfig
from lerobot.optim.schedulers import CosineDecayWithWarmupSchedulerConfig
from lerobot.policies.rtc.configuration_rtc import RTCConfig
from lerobot.utils.constants import ACTION, OBS_STATE

from lerobot_policy_jepawam.compat import delta_queries
from lerobot_policy_jepawam.models.vjepa import OFFICIAL_CHECKPOINTS, VJEPA_NUMERICS, VJEPA_PRESETS

if TYPE_CHECKING:
    from lerobot_policy_jepawam.data.feature_cache import CachePlan
    from lerobot_policy_jepawam.models.vjepa import VJEPAEncoder

# A preset fills in the fields the user did not give: a value given on the command line, in Python or in a saved
# config.json wins, even one equal to the field's default (`given_fields`).
PRESETS: dict[str, dict] = {
    "libero": {},
    # The authors' released LIBERO checkpoint predicts and executes 20 actions per chunk.
    "libero_release": {"chunk_size": 20, "n_action_steps": 20},
    # Paper appendix B.2: one head camera and two wrist cameras, 14-D bimanual actions, x-prediction.
    "robotwin": {
        "camera_keys": [
            "observation.images.head_camera",
            "observation.images.left_camera",
            "observation.images.right_camera",
        ],
        "chunk_size": 50,
        "n_action_steps": 50,
        "future_offset": 50,
        "action_prediction": "x",
    },
    # LeRobot's MetaWorld (`--env.type=metaworld`, `lerobot/metaworld_mt50`): its one camera; state and action (4-D)
    # come from the data. H and δ span the seconds they span in the paper's LIBERO setting: 8 and 31 frames at
    # LIBERO's 20 Hz are 0.4 s and 1.55 s, 32 and 124 frames at MetaWorld's 80 fps (5 MuJoCo steps of 2.5 ms).
    "metaworld": {"camera_keys": ["observation.image"], "chunk_size": 32, "n_action_steps": 32, "future_offset": 124},
    # Trains in minutes on 2 CPU cores (the quickstart on the embedded Fetch tasks). No pretrained weights
    # exist offline, so Qwen is trained fully instead of through LoRA; V-JEPA stays frozen, as in the paper.
    # `qwen_model` (e.g. `lerobot_policy_jepawam.testing.tiny.write_tiny_qwen`) and `vjepa_checkpoint` stay yours.
    "tiny": {
        "camera_keys": ["observation.images.front", "observation.images.side"],
        "vjepa_preset": "vit_tiny_96",
        "vjepa_checkpoint": None,
        "use_lora": False,
        "num_action_placeholders": 16,
        "action_placeholder_token_id": 100,
        "transition_hidden_dim": 128,
        "action_expert_layers": 4,
        "action_expert_heads": 4,
        "action_expert_head_dim": 16,
        "action_expert_hidden_size": 128,
        "action_expert_dropout": 0.0,
        "state_dropout": 0.0,  # the gripper position is half of what a reach needs; don't hide it
        "num_future_tokens": 8,
        "chunk_size": 8,
        "n_action_steps": 2,  # re-plan every 2 steps: a reach is over in ~3, so feedback beats open loop
        "future_offset": 8,
        # The DiT is ~5 % of a step here: 8 draws per sample cost ~20 % more time and fit the chunks better (push on
        # privileged state 28 / 30 against 23 / 30 with 1, the MLP's 28 / 30; README, quickstart).
        "flow_samples_per_condition": 8,
        "dtype": "float32",
        "optimizer_lr": 1e-3,
        "scheduler_warmup_steps": 100,
        "scheduler_decay_steps": 3_000,
        "scheduler_decay_lr": 5e-5,
    },
}

# Where a checkpoint's model.safetensors holds the frozen V-JEPA (`JepaWamPolicy.model.encoder`).
CHECKPOINT_ENCODER = "model.encoder."

# The paper's design ablations, each a field's choices; the first is JEPA-WAM's.
ABLATIONS: dict[str, tuple[str, ...]] = {
    "transition_target": ("joint", "future", "endpoint_diff"),
    "alignment": ("token", "irepa"),
    "action_conditioning": ("placeholders", "full_hidden"),
}


def given_fields(cls: type) -> type:
    """Have a dataclass record the fields each construction was given, by name or position, in `_given`: a field
    still at its default cannot tell whether the caller set it. draccus builds a config from the flags given alone
    (`--policy.*` on the command line, every key of a config.json in `from_pretrained`), so `_given` is what the
    user wrote there."""
    init, names = cls.__init__, [f.name for f in fields(cls) if f.init]

    @functools.wraps(init)
    def __init__(self, *args, **kwargs):
        self._given = frozenset(names[: len(args)]) | kwargs.keys()
        init(self, *args, **kwargs)

    cls.__init__ = __init__
    return cls


@PreTrainedConfig.register_subclass("jepa_wam")
@given_fields
@dataclass
class JepaWamConfig(PreTrainedConfig):
    preset: str | None = None

    # Observation / action interface. `camera_keys` fixes the view order of Z_t and of the target.
    camera_keys: list[str] = field(
        default_factory=lambda: ["observation.images.image", "observation.images.image2"]
    )
    n_obs_steps: int = 1
    chunk_size: int = 8  # H; the authors' release uses 20 (preset `libero_release`)
    n_action_steps: int = 8
    future_offset: int = 31  # δ in frames: 31 for LIBERO, 50 for RoboTwin
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,  # the encoder applies ImageNet statistics itself
            "STATE": NormalizationMode.QUANTILES,  # q01/q99 -> [-1, 1], as the authors
            "ACTION": NormalizationMode.QUANTILES,
        }
    )
    # The suite of the authors' `dataset_statistics.json` whose q01/q99 the processors hold (`libero_spatial_no_noops`),
    # written by `jepawam-import`, so that it travels with the policy; None for a policy trained here.
    unnorm_key: str | None = None
    # The authors' run and checkpoint this policy was imported from (`<run>/checkpoints/<step>.pt`), written by
    # `jepawam-import` and shown on the model card; None for a policy trained here.
    release_source: str | None = None

    # Frozen V-JEPA 2.1 encoder: a preset of `vjepa.VJEPA_PRESETS` and an official `.pt` (path or URL).
    vjepa_preset: str = "vit_large"
    vjepa_checkpoint: str | None = OFFICIAL_CHECKPOINTS["vit_large"]
    vjepa_allow_pickle: bool = False
    # "fp32" keeps the encoder's RoPE, norms and residual stream in fp32; "release_bf16" holds and runs it in bf16
    # as the authors' released policy was trained and evaluated, RoPE frequencies too (`vjepa.VJEPA_NUMERICS`).
    vjepa_numerics: str = "fp32"

    # Shared predictor: projector + Qwen2.5 (hub id or local dir with config, weights and tokenizer).
    qwen_model: str = "Qwen/Qwen2.5-0.5B"
    # Prismatic vision-language initialisation (`torch.load(f)["model"]` with `projector` and
    # `llm_backbone`). With it the projector and base Qwen are frozen, as in the paper; without it the
    # projector is trained, since a frozen random projector would leave the predictor blind.
    vlm_checkpoint: str | None = None
    use_lora: bool = True  # False fine-tunes the whole Qwen backbone
    lora_rank: int = 32
    lora_alpha: int = 64
    lora_dropout: float = 0.1
    num_action_placeholders: int = 64
    # The authors' placeholder: 64 copies of this (frozen) Qwen embedding row, told apart by position.
    action_placeholder_token_id: int = 151386
    max_prompt_tokens: int = 128
    # The authors' prompt ends with `<|im_end|><|endoftext|>`. Their training masks that `<|endoftext|>` (it is Qwen's
    # pad token) while it still counts in the positions; their `predict_action`, which gave the paper's LIBERO
    # numbers, attends it. True appends it, attended, as their deployment does (`jepawam-import` sets it for their
    # released policy); False, for training from scratch, drops the token.
    prompt_end_of_text: bool = False

    # Transition head G_phi and the weight of its loss. 0 is the paper's "V-JEPA only" ablation: no transition
    # prediction at all (no head, no target encoded, no future frame loaded, a feature cache of Z_t alone).
    transition_hidden_dim: int = 2048
    transition_loss_weight: float = 0.5
    # The paper's design ablations (appendix "Design Ablations"); the defaults are JEPA-WAM, see `ABLATIONS`.
    # transition_target "future": E_J(O_t+δ), "endpoint_diff": E_J(O_t+δ) - E_J(O_t), both through the image path.
    transition_target: str = "joint"
    # The predictor layer whose visual hidden states G_phi reads: None is the last, after the final norm;
    # 16 is "Lower-16 align." (the output of decoder layer 16, before any norm).
    transition_layer: int | None = None
    # "irepa": a 3x3 convolution over each view's token grid replaces the token-wise G_phi, and the target is
    # normalised over each view's grid ("iREPA align.").
    alignment: str = "token"
    # "full_hidden": no placeholders; the DiT cross-attends the whole final hidden sequence, padding masked.
    action_conditioning: str = "placeholders"

    # DiT-L flow-matching action expert (StarVLA / GR00T layout).
    action_expert_layers: int = 16
    action_expert_heads: int = 32
    action_expert_head_dim: int = 48
    action_expert_hidden_size: int = 1024
    action_expert_dropout: float = 0.2
    num_future_tokens: int = 32
    state_dropout: float = 0.5
    action_prediction: str = "velocity"  # "velocity" (paper default) or "x" (clean actions; RoboTwin)
    flow_beta_alpha: float = 1.5
    flow_beta_beta: float = 1.0
    flow_time_scale: float = 0.999
    num_timestep_buckets: int = 1000
    num_inference_steps: int = 4
    # Flow-matching draws of (t, eps) per sample and step: the authors' JEPA-WAM takes 1; StarVLA's QwenGR00T
    # repeats 8 (`repeated_diffusion_steps`), cheap where the DiT is small beside the predictor that runs once.
    flow_samples_per_condition: int = 1

    # A `jepawam-cache` directory of Z_t and targets for the training dataset; unset encodes on the fly.
    # Training only: deployment always encodes the live camera frames.
    feature_cache: str | None = None
    # A JSON-lines file lerobot-train appends each optimizer step's losses to (rank 0's batch), a line a step:
    # {"step": N, "loss": ..., and each term `forward` logs}; unset writes nothing. Saved with the config, so a
    # resumed run appends to it: a step written twice counts by its last line.
    loss_log: str | None = None

    # Real-time chunking as pi05's `rtc_config` (`realtime_chunking.py`); lerobot-rollout sets it from --inference.rtc.*
    rtc_config: RTCConfig | None = None

    # Training (paper appendix A.3). `dtype` sets lerobot-train's mixed precision; training and deployment run
    # under autocast to it on CUDA and on CPUs with native bf16/fp16 matmuls (AMX, AVX-512 BF16), where in bf16
    # the frozen layers' weights are also stored in bf16 (`precision.hold_frozen_weights`); float32
    # turns all of it off.
    dtype: str = "bfloat16"
    # torch.compile the encoder, Qwen and the DiT (on their first call; training and deployment alike).
    compile_model: bool = False
    # For lerobot-eval and robots only: LoRA is merged into Qwen and, where the policy computes in bf16, every weight
    # matrix is held in bf16, the trained ones too (no fp32 masters): faster and smaller, same actions within bf16
    # rounding. Such a policy neither trains nor saves (`precision.prepare_for_deployment`).
    deploy_only: bool = False
    optimizer_lr: float = 2e-4
    optimizer_betas: tuple[float, float] = (0.9, 0.999)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 0.0
    optimizer_grad_clip_norm: float = 1.0
    scheduler_warmup_steps: int = 1_800  # 3 percent of 60k; lerobot rescales both for shorter runs
    scheduler_decay_steps: int = 60_000
    scheduler_decay_lr: float = 1e-5

    def __post_init__(self):
        super().__post_init__()
        delta_queries.install()  # made before the dataset: this run's action chunks come from their column
        self._apply_preset()
        if self.vjepa_preset not in VJEPA_PRESETS:
            raise ValueError(f"`vjepa_preset` must be one of {sorted(VJEPA_PRESETS)}, got {self.vjepa_preset!r}")
        if self.vjepa_numerics not in VJEPA_NUMERICS:
            raise ValueError(f"`vjepa_numerics` must be one of {sorted(VJEPA_NUMERICS)}, got {self.vjepa_numerics!r}")
        for name, choices in ABLATIONS.items():
            if getattr(self, name) not in choices:
                raise ValueError(f"`{name}` must be one of {choices}, got {getattr(self, name)!r}")
        if self.transition_layer is not None and self.transition_layer < 1:
            raise ValueError(f"`transition_layer` counts Qwen's decoder layers from 1 (None: the last, after the "
                             f"final norm), got {self.transition_layer}")
        if self.action_prediction not in ("velocity", "x"):
            raise ValueError(f"`action_prediction` must be 'velocity' or 'x', got {self.action_prediction!r}")
        if self.dtype not in ("bfloat16", "float16", "float32"):
            raise ValueError(f"`dtype` must be bfloat16, float16 or float32, got {self.dtype!r}")
        if not 1 <= self.n_action_steps <= self.chunk_size:
            raise ValueError(
                f"`n_action_steps` ({self.n_action_steps}) must be between 1 and `chunk_size` ({self.chunk_size})"
            )
        if self.flow_samples_per_condition < 1:
            raise ValueError(f"`flow_samples_per_condition` must be at least 1, got {self.flow_samples_per_condition}")
        if self.future_offset < 1:
            raise ValueError(f"`future_offset` (δ) must be a positive number of frames, got {self.future_offset}")
        if not self.camera_keys:
            raise ValueError("`camera_keys` must name at least one camera, e.g. ['observation.images.image']")

    def _apply_preset(self) -> None:
        if self.preset is None:
            return
        if self.preset not in PRESETS:
            raise ValueError(f"unknown `preset` {self.preset!r}; choose one of {sorted(PRESETS)}")
        for name, value in PRESETS[self.preset].items():
            if name not in self._given:
                setattr(self, name, list(value) if isinstance(value, list) else value)

    @property
    def observation_delta_indices(self) -> list[int] | None:
        # One list covers every observation key in LeRobot 0.6.1: images and state both get a T=2 axis.
        # A feature cache already holds the targets, so the future frame is not decoded at all (nor, in lerobot-train's
        # DataLoader workers, frame t: `data/camera_reads.py`).
        if self.transition_loss_weight <= 0 or self.feature_cache:
            return None
        return [0, self.future_offset]

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.chunk_size))

    @property
    def reward_delta_indices(self) -> None:
        return None

    def cache_plan(self, encoder: "VJEPAEncoder | None" = None) -> "CachePlan":
        """What `jepawam-cache` stores for this policy: Z_t and, where the transition loss is on, its target, of
        `camera_keys` by the exact frozen encoder it trains with: a built policy's own (`encoder`), else a
        checkpoint's (`pretrained_path`) or `vjepa_checkpoint`'s weights."""
        from lerobot_policy_jepawam.data.feature_cache import CONTENTS, CachePlan
        from lerobot_policy_jepawam.data.files import read_checkpoint_part
        from lerobot_policy_jepawam.models.vjepa import build_encoder, load_pretrained

        if encoder is None:
            encoder = build_encoder(self.vjepa_preset, self.vjepa_numerics)
            if self.pretrained_path:
                encoder.load_state_dict(read_checkpoint_part(self.pretrained_path, CHECKPOINT_ENCODER), strict=True)
            elif self.vjepa_checkpoint:
                load_pretrained(encoder, self.vjepa_checkpoint, self.vjepa_allow_pickle)
            else:
                raise ValueError("`--policy.vjepa_checkpoint` is unset: a random encoder is drawn anew by every "
                                 "policy, so features cached from one could never be used. Pass the V-JEPA checkpoint "
                                 "or `--policy.path`.")
        contents = CONTENTS if self.transition_loss_weight > 0 else ("current",)
        return CachePlan(encoder, list(self.camera_keys), contents, self.future_offset, self.transition_target)

    @property
    def image_size(self) -> int:
        return VJEPA_PRESETS[self.vjepa_preset].img_size

    def validate_features(self) -> None:
        missing = [k for k in self.camera_keys if k not in self.input_features]
        if missing:
            available = sorted(self.image_features)
            raise ValueError(
                f"camera(s) {missing} from `camera_keys` are not in the dataset/policy features "
                f"(cameras available: {available}). Set `--policy.camera_keys` to the cameras to use, "
                "in a fixed order, or rename the dataset keys with `--rename_map`."
            )
        for key in self.camera_keys:
            feature = self.input_features[key]
            if feature.type is not FeatureType.VISUAL or feature.shape[0] != 3:
                raise ValueError(f"`{key}` must be an RGB camera feature (3, H, W), got {feature}")
        if OBS_STATE not in self.input_features:
            raise ValueError(f"JEPA-WAM's action expert needs proprioception: add `{OBS_STATE}` to the dataset")
        if ACTION not in self.output_features:
            raise ValueError(f"JEPA-WAM needs an `{ACTION}` output feature")

    @property
    def state_dim(self) -> int:
        return self.input_features[OBS_STATE].shape[0]

    @property
    def action_dim(self) -> int:
        return self.output_features[ACTION].shape[0]

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> CosineDecayWithWarmupSchedulerConfig:
        return CosineDecayWithWarmupSchedulerConfig(
            peak_lr=self.optimizer_lr,
            decay_lr=self.scheduler_decay_lr,
            num_warmup_steps=self.scheduler_warmup_steps,
            num_decay_steps=self.scheduler_decay_steps,
        )
