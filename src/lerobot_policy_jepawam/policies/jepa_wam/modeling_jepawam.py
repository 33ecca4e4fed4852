"""JEPA-WAM: a latent world action model in V-JEPA space (AAAI-27).

One batch, top to bottom (`JepaWamModel.encode`, then `JepaWamModel.forward`):

    O_t ──V-JEPA image path──> Z_t ──P_vis──┐
    instruction ──Qwen tokenizer────────────┼─> Qwen2.5 + LoRA ──> Q_t^wm ──G_phi──> Ŷ ──cos──> L_wm
    64 action placeholders ─────────────────┘                  └─> C_t ──DiT flow expert──> L_act
    (O_t, O_t+δ) ──V-JEPA video path──> Y_{t,t+δ} (stop-gradient target) ─────────────────┘

    L = L_act + λ_wm L_wm.  At deployment only the upper path up to the DiT runs. With a feature cache
    (`feature_cache.py`) training reads Z_t and Y from disk instead of running V-JEPA. The paper's design
    ablations (`configuration_jepawam.ABLATIONS`) swap Y, G_phi and what conditions the DiT.
"""

import logging
from collections import deque
from contextlib import contextmanager
from pathlib import Path
from typing import Unpack

import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_STATE
from lerobot.utils.device_utils import resolve_safetensors_device
from safetensors.torch import load_model
from torch import Tensor, nn

from lerobot_policy_jepawam.data.feature_cache import CONTENTS
from lerobot_policy_jepawam.data.files import check_qwen_files, read_safetensors, save_atomically
from lerobot_policy_jepawam.models.action_expert import FlowMatchingActionExpert
from lerobot_policy_jepawam.models.predictor import SharedPredictor, load_qwen, save_qwen_files
from lerobot_policy_jepawam.models.representation import encode_current, transition_target
from lerobot_policy_jepawam.models.transition_head import build_transition_head
from lerobot_policy_jepawam.models.vjepa import build_encoder, load_pretrained
from lerobot_policy_jepawam.policies.common import JepaPolicyMixin
from lerobot_policy_jepawam.policies.jepa_wam.camera_frames import camera_frames
from lerobot_policy_jepawam.policies.jepa_wam.configuration_jepawam import JepaWamConfig
from lerobot_policy_jepawam.policies.jepa_wam.episode_noise import EpisodeNoise
from lerobot_policy_jepawam.policies.jepa_wam.peft_fine_tuning import PeftFineTuning
from lerobot_policy_jepawam.policies.jepa_wam.precision import (
    compute_autocast,
    compute_dtype,
    hold_frozen_weights,
    prepare_for_deployment,
)
from lerobot_policy_jepawam.policies.jepa_wam.realtime_chunking import RealTimeChunking, RTCArguments
from lerobot_policy_jepawam.policies.processor_steps import split_future_frames

logger = logging.getLogger(__name__)

QWEN_SUBDIR = "qwen"  # Qwen config + tokenizer saved beside model.safetensors


class JepaWamModel(nn.Module):
    def __init__(self, config: JepaWamConfig, from_checkpoint_dir: str | None = None,
                 compute: torch.dtype | None = None):
        """Backbones load their pretrained weights here unless the whole model is about to be restored
        from a JEPA-WAM checkpoint (`from_checkpoint_dir`), which then needs no hub or V-JEPA file. Each backbone's
        frozen weights are held in `compute` precision as soon as it is built (`hold_frozen_weights`), so that
        loading never has the whole model in fp32 at once."""
        super().__init__()
        self.encoder = build_encoder(config.vjepa_preset, config.vjepa_numerics)
        if from_checkpoint_dir is None and config.vjepa_checkpoint:
            load_pretrained(self.encoder, config.vjepa_checkpoint, config.vjepa_allow_pickle)
        elif from_checkpoint_dir is None:
            logger.warning("`vjepa_checkpoint` is unset: the frozen V-JEPA encoder keeps its random weights.")
        self.encoder.requires_grad_(False)
        self.encoder.eval()
        hold_frozen_weights(self.encoder, compute)

        if from_checkpoint_dir is None:
            llm, tokenizer = load_qwen(config.qwen_model, weights=True)
        else:
            llm, tokenizer = load_qwen(from_checkpoint_dir, weights=False)
        self.predictor = SharedPredictor(config, llm, tokenizer, visual_dim=self.encoder.embed_dim,
                                         load_vlm=from_checkpoint_dir is None)
        hold_frozen_weights(self.predictor, compute)
        d_llm = self.predictor.hidden_size
        self.transition_head = build_transition_head(config, d_llm, self.encoder.embed_dim, self.encoder.spec.grid)
        self.target_kind = config.transition_target
        self.action_expert = FlowMatchingActionExpert(config, condition_dim=d_llm)

    def train(self, mode: bool = True):
        super().train(mode)
        self.encoder.eval()  # frozen: never in training mode
        return self

    def encode(self, images: Tensor, future_images: Tensor | None) -> tuple[Tensor, Tensor | None]:
        """Frozen V-JEPA: Z_t from the current views (B, V, 3, H, W) alone, and the `transition_target` when the
        future views are given, in a separate pass."""
        z_t = encode_current(self.encoder, images)
        if future_images is None:
            return z_t, None
        return z_t, transition_target(self.encoder, self.target_kind, images, future_images, z_t)

    def condition(self, z_t: Tensor, tasks: list[str]) -> tuple[Tensor, Tensor, Tensor | None]:
        """Z_t + instructions -> (Q_t^wm, C_t, C_t's key mask: None but under `full_hidden`)."""
        input_ids, prompt_mask = self.predictor.tokenize(tasks, z_t.device)
        return self.predictor(z_t, input_ids, prompt_mask)

    def forward(self, z_t: Tensor, target: Tensor | None, state: Tensor, tasks: list[str], actions: Tensor,
                action_is_pad: Tensor | None) -> dict[str, Tensor]:
        q_wm, c_t, c_mask = self.condition(z_t, tasks)
        losses = {"action_loss": self.action_expert.loss(c_t, state, actions, action_is_pad, c_mask)}
        if target is not None:
            losses["transition_loss"] = self.transition_head.loss(q_wm, target)
        return losses

    @torch.no_grad()
    def sample_actions(self, images: Tensor, state: Tensor, tasks: list[str], noise: Tensor | None,
                       guidance=None) -> Tensor:
        _, c_t, c_mask = self.condition(encode_current(self.encoder, images), tasks)
        return self.action_expert.sample(c_t, state, noise, c_mask, guidance)


class JepaWamPolicy(JepaPolicyMixin, PeftFineTuning, RealTimeChunking, PreTrainedPolicy):
    config_class = JepaWamConfig
    name = "jepa_wam"
    # Blocks to wrap one by one under FSDP (read by LeRobot > 0.6.1; harmless before).
    _fsdp_wrap_modules = ["VJEPABlock", "Qwen2DecoderLayer", "BasicTransformerBlock"]

    def __init__(self, config: JepaWamConfig, dataset_stats=None, dataset_meta=None,
                 from_checkpoint_dir: str | None = None, **kwargs):
        super().__init__(config)
        if config.deploy_only and config.use_peft:
            raise ValueError("`deploy_only` merges Qwen's LoRA before LeRobot loads a PEFT adapter, which holds the "
                             "fine-tuned copy of that LoRA: drop `--policy.deploy_only` for a PEFT checkpoint.")
        # With a feature cache, training reads Z_t and the target from it and no camera frame.
        self.init_policy(config, dataset_meta, world_model=config.transition_loss_weight > 0,
                         cameras_from_cache=bool(config.feature_cache))
        # Decided once, for the device lerobot places the policy on (`config.device`).
        self.compute_dtype = compute_dtype(config, torch.device(config.device).type)
        self.model = JepaWamModel(config, from_checkpoint_dir, self.compute_dtype)
        if config.deploy_only and from_checkpoint_dir is None:  # else after the checkpoint loads
            prepare_for_deployment(self.model, self.compute_dtype)
        # Training noise, flow times and dropout are drawn from a stream seeded by (run seed, step, rank),
        # both saved with the weights: a resumed run replays exactly, whatever else the loop draws.
        self.register_buffer("rng_seed", torch.tensor(torch.initial_seed() % 2**62, dtype=torch.long))
        self.register_buffer("train_step", torch.zeros((), dtype=torch.long))
        if config.compile_model:
            for module in (self.model.encoder, self.model.predictor.llm, self.model.action_expert.model):
                module.compile()  # in place: the state dict keeps its keys
        self.init_rtc_processor()
        self._episode_noise = EpisodeNoise(config.chunk_size, config.action_dim)
        self.reset()

    def get_optim_params(self) -> list[nn.Parameter]:
        if self.config.deploy_only:
            raise ValueError("a `deploy_only` policy cannot train: its LoRA is merged into Qwen and its weights are "
                             "held for inference. Train without `--policy.deploy_only=true`.")
        return [p for p in self.parameters() if p.requires_grad]

    def reset(self) -> None:
        self._action_queue: deque[Tensor] = deque(maxlen=self.config.n_action_steps)
        self._episode_noise.reset()

    # --- batch plumbing -------------------------------------------------------------------------

    def _state(self, batch: dict[str, Tensor]) -> Tensor:
        state = batch[OBS_STATE]
        if state.shape[-1] != self.config.state_dim:
            raise ValueError(f"`{OBS_STATE}` has {state.shape[-1]} dims, the policy was built for "
                             f"{self.config.state_dim}")
        if not torch.isfinite(state).all():
            raise ValueError(f"`{OBS_STATE}` contains NaN or inf; fix the robot/env reading or the dataset")
        return state

    @staticmethod
    def _tasks(batch: dict, batch_size: int) -> list[str]:
        tasks = batch.get("task")
        if tasks is None:
            raise KeyError("`task` (the language instruction) is missing from the batch")
        return [tasks] * batch_size if isinstance(tasks, str) else list(tasks)

    # --- training -------------------------------------------------------------------------------

    @contextmanager
    def _step_rng(self):
        rank = torch.distributed.get_rank() if torch.distributed.is_initialized() else 0
        seed = (int(self.rng_seed) * 1_000_003 + int(self.train_step) * 7_919 + rank) % 2**62
        devices = [torch.cuda.current_device()] if self.rng_seed.is_cuda else []
        with torch.random.fork_rng(devices=devices):
            torch.manual_seed(seed)
            yield

    def _autocast(self):
        return compute_autocast(self.compute_dtype, self.rng_seed.device.type)

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        with self._step_rng(), self._autocast():
            return self._forward(batch)

    def _forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        with_target = self.config.transition_loss_weight > 0
        # A batch straight from the dataset, not through the preprocessor (whose first step this is; processors
        # saved by 0.1.0 lack it), still holds frames t and t+δ on one axis.
        batch = split_future_frames(batch, list(self.config.camera_keys))
        if self.config.feature_cache:
            features = self.cached_features(batch, CONTENTS if with_target else ("current",),
                                            lambda: self.model.encoder, self.config.camera_keys,
                                            self.config.transition_target)
            z_t, target = features["current"], features.get("target")
        else:
            images, future = camera_frames(self.config, batch)
            if with_target and future is None:
                raise ValueError(f"training with `transition_loss_weight` > 0 needs frames t and t+δ of each camera "
                                 f"(B, 2, 3, H, W) from `observation_delta_indices` = [0, {self.config.future_offset}]")
            z_t, target = self.model.encode(images, future if with_target else None)
        actions = batch[ACTION]
        if actions.shape[-1] != self.config.action_dim:
            raise ValueError(f"`{ACTION}` has {actions.shape[-1]} dims, the policy was built for "
                             f"{self.config.action_dim}")
        losses = self.model(z_t, target, self._state(batch), self._tasks(batch, len(z_t)), actions,
                            batch.get("action_is_pad"))
        loss = losses["action_loss"] + self.config.transition_loss_weight * losses.get("transition_loss", 0.0)
        losses = {name: value.detach() for name, value in losses.items()}
        # Same keys on every step and rank (LeRobot reduces them across processes).
        logs = {name: losses[name].item() if name in losses else 0.0 for name in ("action_loss", "transition_loss")}
        return self.logged(loss, logs)

    # --- deployment -----------------------------------------------------------------------------

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], noise: Tensor | None = None,
                             **rtc: Unpack[RTCArguments]) -> Tensor:
        """(B, chunk_size, action_dim) from the current frames only: no target, no transition head. Under RTC, the
        previous chunk's leftover and the inference delay make it continue that chunk (`realtime_chunking`)."""
        images, _ = camera_frames(self.config, batch)
        with self._autocast():
            actions = self.model.sample_actions(images, self._state(batch), self._tasks(batch, len(images)), noise,
                                                self.rtc_guidance(**rtc))
        return actions.float()

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        if not self._action_queue:
            if noise is None:  # the same actions per episode whatever the eval batch size
                noise = self._episode_noise.draw(batch, len(batch[OBS_STATE]), self.rng_seed.device)
            chunk = self.predict_action_chunk(batch, noise=noise)[:, : self.config.n_action_steps]
            self._action_queue.extend(chunk.transpose(0, 1))  # queue of (B, action_dim) steps
        return self._action_queue.popleft()

    # --- checkpoints ----------------------------------------------------------------------------

    def _save_pretrained(self, save_directory: Path, state_dict: dict[str, Tensor] | None = None) -> None:
        if self.config.deploy_only:  # Qwen's base weights now include LoRA, which a reload would add again
            raise ValueError("a `deploy_only` policy cannot be saved: its LoRA is merged into Qwen's weights. Save or "
                             "push the checkpoint it was loaded from.")

        def write(staging: Path) -> None:
            super(JepaWamPolicy, self)._save_pretrained(staging, state_dict=state_dict)
            save_qwen_files(self.model.predictor, staging / QWEN_SUBDIR)

        save_atomically(save_directory, write)

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path: str | Path, *, config: PreTrainedConfig | None = None,
                        revision: str | None = None, cache_dir: str | Path | None = None,
                        force_download: bool = False, token: str | bool | None = None,
                        local_files_only: bool = False, **kwargs) -> "JepaWamPolicy":
        hub = dict(revision=revision, cache_dir=cache_dir, force_download=force_download, token=token,
                   local_files_only=local_files_only)
        path = Path(pretrained_name_or_path)
        if path.is_dir():
            qwen_dir = path / QWEN_SUBDIR
        else:
            from huggingface_hub import snapshot_download

            qwen_dir = Path(snapshot_download(str(pretrained_name_or_path), allow_patterns=[f"{QWEN_SUBDIR}/*"],
                                              **hub)) / QWEN_SUBDIR
        check_qwen_files(pretrained_name_or_path, qwen_dir)
        return super().from_pretrained(pretrained_name_or_path, config=config, from_checkpoint_dir=str(qwen_dir),
                                       **hub, **kwargs)

    @classmethod
    def _load_as_safetensor(cls, model, model_file: str, map_location: str, strict: bool):
        # A key mismatch would leave part of the policy randomly initialised: refuse it loudly.
        try:
            missing, unexpected = read_safetensors(model_file, lambda f: load_model(
                model, f, strict=False, device=resolve_safetensors_device(map_location)))
        except RuntimeError as err:
            if "size mismatch" not in str(err):
                raise
            raise RuntimeError(
                f"{model_file} was trained with other feature sizes than this configuration "
                f"(`{OBS_STATE}` {model.config.state_dim}-D, `{ACTION}` {model.config.action_dim}-D here): "
                f"make the env or dataset deliver the checkpoint's state/action dims. Details: {err}") from err
        if missing or unexpected:
            raise RuntimeError(f"{model_file} does not match this JEPA-WAM configuration: missing keys "
                               f"{missing[:10]}, unexpected keys {unexpected[:10]}")
        if model.config.deploy_only:
            prepare_for_deployment(model.model, model.compute_dtype)
        return model
