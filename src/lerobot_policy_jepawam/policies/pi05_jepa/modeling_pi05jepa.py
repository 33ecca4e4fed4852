"""pi05_jepa: π0.5 trained with JEPA-WAM's latent world-model loss (paper §3.4, appendix A.4/A.5).

One training pass (`PI05JepaPytorch.forward`), one `paligemma_with_expert.forward` call:

    VLM stream:    [ images | language | 64 future tokens ]   ──> R_t ──SpatialTargetHead──> Ŷ ──cos──> L_wm
    expert stream: [ noisy action chunk ]                     ──> v_t ──────────────────────────────> L_flow
    target:        V-JEPA 2.1 ViT-g (O_t, O_t+δ), frozen, never saved ─────────────────────────────┘

    L = L_flow + λ(step) L_wm.

The future tokens form their own attention block at the end of the prefix: they read images, language and
each other; nothing earlier reads them, and the action rows are masked from them. Action positions are
pi05's, so the actions, and with them inference, are exactly pi05's: `sample_actions` never builds the
future tokens.
"""

import logging

import torch
import torch.nn.functional as F
from lerobot.policies.common.vla_utils import make_att_2d_masks, prepare_attention_masks_4d
from lerobot.policies.pi05.modeling_pi05 import PI05Policy, PI05Pytorch
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS
from lerobot.utils.import_utils import require_package
from safetensors.torch import load_file
from torch import Tensor, nn

from lerobot_policy_jepawam.data.files import read_safetensors
from lerobot_policy_jepawam.models.representation import joint_target
from lerobot_policy_jepawam.models.transition_head import patch_cosine_distance
from lerobot_policy_jepawam.models.vjepa import MLP, VJEPA_PRESETS, VJEPAEncoder, build_encoder, load_pretrained
from lerobot_policy_jepawam.policies.common import JepaPolicyMixin
from lerobot_policy_jepawam.policies.pi05_jepa.configuration_pi05jepa import PI05JepaConfig
from lerobot_policy_jepawam.policies.processor_steps import future_key, stacked_frames

logger = logging.getLogger(__name__)

# Parameters pi05 does not have: the only keys a pi05 checkpoint may lack.
NEW_KEY_PREFIXES = ("model.future_tokens", "model.spatial_head.", "train_step")


class SpatialTargetHead(MLP):
    """R_t (B, g², width) -> Ŷ (B, V·N, D): LayerNorm -> Linear -> GELU -> Linear per token, the g x g map
    bilinearly upsampled to the teacher's grid (8x8 -> 24x24 at full size). With V target cameras the last
    layer emits V·D channels, one D-slice per camera, in the camera order of the target."""

    def __init__(self, width: int, target_dim: int, num_cameras: int, grid: int, target_grid: int):
        # tanh: the authors' JAX `nnx.gelu` default
        super().__init__(width, width, num_cameras * target_dim, approximate="tanh", norm=True)
        self.grid, self.target_grid, self.num_cameras, self.target_dim = grid, target_grid, num_cameras, target_dim

    def forward(self, hidden: Tensor) -> Tensor:
        b, n, _ = hidden.shape
        if n != self.grid**2:
            raise ValueError(f"expected {self.grid ** 2} future tokens, got {n}")
        x = super().forward(hidden)  # (B, g², V·D), row-major over the g x g map
        x = x.transpose(1, 2).reshape(b, -1, self.grid, self.grid)
        # align_corners=False is the half-pixel sampling of the authors' `jax.image.resize(method="linear")`.
        x = F.interpolate(x, size=(self.target_grid, self.target_grid), mode="bilinear", align_corners=False)
        x = x.reshape(b, self.num_cameras, self.target_dim, self.target_grid**2)
        return x.transpose(2, 3).reshape(b, self.num_cameras * self.target_grid**2, self.target_dim)


class PI05JepaPytorch(PI05Pytorch):
    """pi05's model plus the future tokens and the spatial head. `sample_actions` is inherited unchanged."""

    def __init__(self, config: PI05JepaConfig, rtc_processor=None):
        super().__init__(config, rtc_processor=rtc_processor)
        width = self.paligemma_with_expert.paligemma.config.text_config.hidden_size
        self.future_tokens = nn.Parameter(torch.randn(config.num_future_tokens, width) * config.future_token_std)
        teacher = VJEPA_PRESETS[config.vjepa_teacher_preset]
        self.spatial_head = SpatialTargetHead(width, teacher.embed_dim, len(config.target_cameras),
                                              config.future_grid, teacher.grid)

    def attention_layout(self, prefix_pad_masks: Tensor, prefix_att_masks: Tensor, suffix_pad_masks: Tensor,
                         suffix_att_masks: Tensor) -> tuple[Tensor, Tensor]:
        """2D mask (B, L, L) and positions (B, L) over [prefix | future | suffix].

        The future tokens open a new causal block, so the prefix cannot see them and they see the prefix and
        each other; the action rows, which the block rule would let see them, are masked from them. Prefix and
        suffix positions are pi05's (the suffix continues right after the valid prefix tokens, as in
        `denoise_step`); the future tokens take the positions after the prefix too, unseen by the actions."""
        b, n_future = prefix_pad_masks.shape[0], self.config.num_future_tokens
        future_pad = prefix_pad_masks.new_ones(b, n_future)
        future_att = torch.zeros(b, n_future, dtype=prefix_att_masks.dtype, device=prefix_att_masks.device)
        future_att[:, 0] = True
        pad = torch.cat([prefix_pad_masks, future_pad, suffix_pad_masks], dim=1)
        att = torch.cat([prefix_att_masks, future_att, suffix_att_masks], dim=1)
        att_2d = make_att_2d_masks(pad, att)
        start, end = prefix_pad_masks.shape[1], prefix_pad_masks.shape[1] + n_future
        att_2d[:, end:, start:end] = False

        n_valid = prefix_pad_masks.sum(dim=1, keepdim=True)
        positions = torch.cat([
            torch.cumsum(prefix_pad_masks, dim=1) - 1,
            n_valid + torch.arange(n_future, device=n_valid.device),
            n_valid + torch.cumsum(suffix_pad_masks, dim=1) - 1,
        ], dim=1)
        return att_2d, positions

    def forward(self, images, img_masks, tokens, masks, actions, noise, time) -> tuple[Tensor, Tensor]:
        """-> pi05's per-element flow loss (B, chunk, max_action_dim) and the predicted target Ŷ (B, V·N, D)."""
        time_expanded = time[:, None, None]
        x_t = time_expanded * noise + (1 - time_expanded) * actions
        u_t = noise - actions

        prefix_embs, prefix_pad_masks, prefix_att_masks = self.embed_prefix(images, img_masks, tokens, masks)
        suffix_embs, suffix_pad_masks, suffix_att_masks, adarms_cond = self.embed_suffix(x_t, time)
        future_embs = self.future_tokens[None].expand(prefix_embs.shape[0], -1, -1)
        vlm_dtype = self.paligemma_with_expert.paligemma.model.language_model.layers[0].self_attn.q_proj.weight.dtype
        if vlm_dtype == torch.bfloat16:
            suffix_embs = suffix_embs.to(dtype=torch.bfloat16)
            prefix_embs = prefix_embs.to(dtype=torch.bfloat16)
        vlm_embs = torch.cat([prefix_embs, future_embs.to(prefix_embs.dtype)], dim=1)

        att_2d_masks, position_ids = self.attention_layout(prefix_pad_masks, prefix_att_masks, suffix_pad_masks,
                                                           suffix_att_masks)
        att_2d_masks_4d = prepare_attention_masks_4d(att_2d_masks)

        def forward_func(vlm_embs, suffix_embs, att_2d_masks_4d, position_ids, adarms_cond):
            (vlm_out, suffix_out), _ = self.paligemma_with_expert.forward(
                attention_mask=att_2d_masks_4d,
                position_ids=position_ids,
                past_key_values=None,
                inputs_embeds=[vlm_embs, suffix_embs],
                use_cache=False,
                adarms_cond=[None, adarms_cond],
            )
            return vlm_out, suffix_out

        vlm_out, suffix_out = self._apply_checkpoint(
            forward_func, vlm_embs, suffix_embs, att_2d_masks_4d, position_ids, adarms_cond
        )
        suffix_out = suffix_out[:, -self.config.chunk_size :].to(dtype=torch.float32)
        v_t = self._apply_checkpoint(self.action_out_proj, suffix_out)
        future_out = vlm_out[:, prefix_embs.shape[1] :].to(dtype=torch.float32)
        return F.mse_loss(u_t, v_t, reduction="none"), self.spatial_head(future_out)


class PI05JepaPolicy(JepaPolicyMixin, PI05Policy):
    config_class = PI05JepaConfig
    name = "pi05_jepa"

    def __init__(self, config: PI05JepaConfig, dataset_meta=None, **kwargs):
        # PI05Policy.__init__ less its hard-coded `PI05Pytorch`, so the model is built once.
        require_package("transformers", extra="pi")
        PreTrainedPolicy.__init__(self, config)
        # Not `cameras_from_cache`: PaliGemma encodes frame t of every camera; the cache spares the t+δ frames alone.
        self.init_policy(config, dataset_meta)
        self.init_rtc_processor()
        self.model = PI05JepaPytorch(config, rtc_processor=self.rtc_processor)
        if config.gradient_checkpointing:
            self.model.gradient_checkpointing_enable()
        # Optimizer steps taken, saved with the weights, so λ's warmup resumes where it stopped.
        self.register_buffer("train_step", torch.zeros((), dtype=torch.long))
        # The ViT-g teacher lives in a tuple, which nn.Module does not register: it never enters the state
        # dict, the optimizer or `.to()`. Only training builds it: up front when a dataset is given (lerobot-train),
        # so a bad checkpoint path fails before the first step, else at the first `forward`.
        self._teacher: tuple[VJEPAEncoder, ...] = ()
        self.to(config.device)
        if dataset_meta is not None:
            self.teacher(torch.device("cpu" if config.feature_cache else config.device))
        self.reset()

    # --- training -------------------------------------------------------------------------------

    def wm_weight(self) -> float:
        """λ(step) = wm_loss_weight · min(step / wm_warmup_steps, 1), as the authors' `scripts/train.py`."""
        if self.config.wm_warmup_steps == 0:
            return self.config.wm_loss_weight
        return self.config.wm_loss_weight * min(int(self.train_step) / self.config.wm_warmup_steps, 1.0)

    def teacher(self, device: torch.device) -> VJEPAEncoder:
        if not self._teacher:
            encoder = build_encoder(self.config.vjepa_teacher_preset)
            if self.config.vjepa_teacher_checkpoint:
                load_pretrained(encoder, self.config.vjepa_teacher_checkpoint, self.config.vjepa_allow_pickle,
                                setting="vjepa_teacher_checkpoint")
            else:
                logger.warning("`vjepa_teacher_checkpoint` is unset: the V-JEPA teacher is random, so L_wm "
                               "teaches nothing. Set it to vjepa2_1_vitg_384.pt for real training.")
            self._teacher = (encoder.requires_grad_(False).eval(),)
        encoder = self._teacher[0]
        if encoder.patch_embed.proj.weight.device != device:
            encoder.to(device)
        return encoder

    def world_model_target(self, batch: dict[str, Tensor]) -> Tensor:
        """Y = sg[ViT-g(O_t, O_t+δ)] of the target cameras -> (B, V·N, D)."""
        if self.config.feature_cache:
            return self._cached_target(batch)
        cameras = self.config.target_cameras
        absent = [future_key(cam) for cam in cameras if future_key(cam) not in batch]
        if absent:
            raise KeyError(f"training pi05_jepa needs the t+δ frames {absent}, which the pi05_jepa preprocessor "
                           "(`make_pi05_jepa_pre_post_processors`) splits off the dataset's [t, t+δ] frames. "
                           "Processors loaded from a plain pi05 checkpoint lack that step: see the README section "
                           "on fine-tuning from pi05_base.")
        current, future = stacked_frames(batch, cameras)
        return joint_target(self.teacher(current.device), current, future)

    def _cached_target(self, batch: dict[str, Tensor]) -> Tensor:
        features = self.cached_features(batch, ("target",), lambda: self.teacher(torch.device("cpu")),
                                        self.config.target_cameras)
        self._teacher = ()  # it was only needed to check the cache's weights hash
        return features["target"]

    def _check_single_frame(self, batch: dict[str, Tensor]) -> None:
        stacked = [key for key in self.config.image_features if key in batch and batch[key].ndim == 5]
        if stacked:
            raise ValueError(f"{stacked} still hold frames t and t+δ (B, 2, 3, H, W): the batch did not go through "
                             "the pi05_jepa preprocessor, whose first steps hand pi05 frame t only (processors "
                             "loaded from a plain pi05 checkpoint lack it; see the README on pi05_base).")

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        """pi05's flow-matching loss (same noise and time draws) + λ(step) · L_wm."""
        self._check_single_frame(batch)
        images, img_masks = self._preprocess_images(batch)
        tokens, masks = batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK]
        actions = self.prepare_action(batch)
        noise = self.model.sample_noise(actions.shape, actions.device)
        time = self.model.sample_time(actions.shape[0], actions.device)
        action_losses, prediction = self.model.forward(images, img_masks, tokens, masks, actions, noise, time)
        target = self.world_model_target(batch)

        action_losses = action_losses[:, :, : self.config.output_features[ACTION].shape[0]]
        action_per_sample = action_losses.mean(dim=(1, 2))
        wm_per_sample = patch_cosine_distance(prediction, target, dim=1)
        weight = self.wm_weight()
        per_sample = action_per_sample + weight * wm_per_sample
        loss_dict = {
            "loss_per_dim": action_losses.mean(dim=[0, 1]).detach().cpu().numpy().tolist(),
            "action_loss": action_per_sample.mean().item(),
            "wm_loss": wm_per_sample.mean().item(),
            "wm_weight": weight,
            "loss": per_sample.mean().item(),
        }
        return self.logged(per_sample if reduction == "none" else per_sample.mean(), loss_dict)

    def _validate_peft_config(self, peft_config) -> None:
        # pi05's default LoRA targets only the action expert, which L_wm never reaches, and PEFT freezes the
        # future tokens: the world-model loss would train nothing but the head.
        raise ValueError("pi05_jepa does not support `--peft.*` yet: drop the PEFT flags and fine-tune fully "
                         "(as the authors did), or use `--policy.type=pi05` for LoRA.")

    # --- checkpoints ----------------------------------------------------------------------------

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, **kwargs) -> "PI05JepaPolicy":
        # pi05's own loader prints and returns random weights on any failure; LeRobot's base loader with the
        # strict `_load_as_safetensor` below raises instead.
        return super(PI05Policy, cls).from_pretrained(pretrained_name_or_path, **kwargs)

    @classmethod
    def _load_as_safetensor(cls, model: "PI05JepaPolicy", model_file: str, map_location: str, strict: bool):
        state_dict = read_safetensors(model_file, load_file)
        model.load_checkpoint_state(state_dict, source=model_file)
        return model

    def load_checkpoint_state(self, state_dict: dict[str, Tensor], source: str = "state dict") -> None:
        """Load a pi05_jepa checkpoint strictly, or a pi05 one (lerobot/pi05_base) with only the new parameters
        (future tokens, spatial head, step counter) keeping their fresh values. Any other gap raises."""
        state_dict = self._fix_pytorch_state_dict_keys(state_dict, self.config)
        own = self.state_dict()
        # pi05 checkpoints may store keys without the policy's "model." prefix (see PI05Policy.from_pretrained).
        state_dict = {k if k in own or k.startswith("model.") else f"model.{k}": v for k, v in state_dict.items()}
        new_keys = {k for k in own if k.startswith(NEW_KEY_PREFIXES)}
        if not new_keys & state_dict.keys():
            logger.info("%s is a pi05 checkpoint: initialising %d new pi05_jepa tensors", source, len(new_keys))
            state_dict |= {k: own[k] for k in new_keys}
        missing = sorted(own.keys() - state_dict.keys())
        unexpected = sorted(state_dict.keys() - own.keys())
        if missing or unexpected:
            raise ValueError(f"{source} does not fit this pi05_jepa policy: missing keys {missing[:10]}"
                             f"{' ...' if len(missing) > 10 else ''}, unexpected keys {unexpected[:10]}"
                             f"{' ...' if len(unexpected) > 10 else ''}. Load a pi05 or pi05_jepa checkpoint "
                             "of the same sizes (paligemma/action-expert variants, max_state/action_dim).")
        resized = [f"{k}: {tuple(v.shape)} here, {tuple(state_dict[k].shape)} in the checkpoint"
                   for k, v in own.items() if v.shape != state_dict[k].shape]
        if resized:
            raise ValueError(f"{source} has other tensor sizes than this pi05_jepa policy: {resized[:5]}. Match "
                             "the checkpoint's `max_state_dim`/`max_action_dim`, variants and `num_future_tokens`.")
        self.load_state_dict(state_dict, strict=True)
