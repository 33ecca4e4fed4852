"""Latency of one action chunk at batch 1: deployed JEPA-WAM vs LeRobot 0.6.1 pi05 and vla_jepa, and its parts alone.

    PYTHONPATH=src python -m benchmarks.latency --views 2 3 --warmup 1 --repeats 3 --json latency.json

All weights are random (no hub download); each model runs in a fresh process, so each peak RSS is its own: the
peak while running chunks (the high-water mark restarts once the model is built) and, apart, the peak of building it.
`--tiny` runs the same path on tiny models in seconds (tests/test_benchmarks.py): it checks plumbing, not speed.
"""

import argparse
import contextlib
import functools
import json
import multiprocessing
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.utils.constants import ACTION, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS, OBS_STATE
from torch.utils.flop_counter import FlopCounterMode

from lerobot_policy_jepawam.data.files import write_atomically

TASK = "put the black bowl on the plate"
IMAGE_SIZE = 224  # camera frames as fed to every policy; each resizes them itself (JEPA-WAM to 384, pi05 to 224)
# About the length of pi05's "Task: ..., State: ...;\nAction: " prompt; it attends over all 200 padded positions anyway.
PI05_PROMPT_TOKENS = 48
PI05_VOCAB = 257152
# Qwen/Qwen3-VL-2B-Instruct's config.json (text: Qwen3-1.7B; vision: 24 x 1024 ViT with DeepStack), written from
# memory with no hub access; it gives vla_jepa the 2.77B parameters that the project's peers.md notes count.
QWEN3_VL_2B_TEXT = dict(hidden_size=2048, intermediate_size=6144, num_hidden_layers=28, num_attention_heads=16,
                        num_key_value_heads=8, head_dim=128, vocab_size=151936, max_position_embeddings=262144,
                        rope_parameters={"rope_type": "default", "rope_theta": 5e6,
                                         "mrope_section": [24, 20, 20], "mrope_interleaved": True},
                        tie_word_embeddings=True)
QWEN3_VL_2B_VISION = dict(depth=24, hidden_size=1024, intermediate_size=4096, num_heads=16, out_hidden_size=2048,
                          patch_size=16, spatial_merge_size=2, temporal_patch_size=2, num_position_embeddings=2304,
                          deepstack_visual_indexes=[5, 11, 17])
QWEN3_VL_TINY_TEXT = dict(hidden_size=64, intermediate_size=128, num_hidden_layers=2, num_attention_heads=4,
                          num_key_value_heads=2, head_dim=16, vocab_size=512,
                          rope_parameters={"rope_type": "default", "rope_theta": 5e6,
                                           "mrope_section": [4, 2, 2], "mrope_interleaved": True},
                          tie_word_embeddings=True)
QWEN3_VL_TINY_VISION = dict(depth=2, hidden_size=32, intermediate_size=64, num_heads=2, out_hidden_size=64,
                            deepstack_visual_indexes=[0])
# Qwen3-VL's preprocessor_config.json (from memory): 16 px patches merged 2x2, at least 256x256 pixels per image,
# so a 224x224 frame becomes 64 visual tokens.
QWEN3_VL_IMAGE_PROCESSOR = dict(patch_size=16, merge_size=2, temporal_patch_size=2, image_mean=[0.5] * 3,
                                image_std=[0.5] * 3, size={"shortest_edge": 65536, "longest_edge": 16777216})
QWEN3_VL_SPECIALS = ["<|vision_start|>", "<|vision_end|>", "<|image_pad|>", "<|video_pad|>"]
# Qwen's chat layout for one user turn of images then text; vla_jepa only ever sends that.
QWEN3_VL_CHAT_TEMPLATE = (
    "{% for message in messages %}<|im_start|>{{ message['role'] }}\n"
    "{% for item in message['content'] %}{% if item['type'] == 'image' %}<|vision_start|><|image_pad|><|vision_end|>"
    "{% elif item['type'] == 'text' %}{{ item['text'] }}{% endif %}{% endfor %}<|im_end|>\n{% endfor %}"
    "{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)


@dataclass(frozen=True)
class Setting:
    name: str
    cameras: tuple[str, ...]
    state_dim: int
    action_dim: int


SETTINGS = {
    2: Setting("LIBERO", ("observation.images.image", "observation.images.image2"), 8, 7),
    3: Setting("RoboTwin", ("observation.images.head_camera", "observation.images.left_camera",
                            "observation.images.right_camera"), 14, 14),
}
# The speed issue's measurements (one core, fp32, random weights, batch 1), in seconds per chunk, to compare against.
ISSUE_REFERENCE_S = {"pi05, 2 views (3.7 TFLOP)": 104, "pi05, 3 views": 139, "vla_jepa, 2 views": 31,
                     "V-JEPA ViT-L 384 x 2 views": 19.9, "Qwen2-0.5B over ~1.26k tokens": 25.3, "DiT-L 4 steps": 5.4}
MODELS = ["jepa_wam", "jepa_wam.trainable", "pi05", "vla_jepa"]
PARTS = ["jepa_wam.vjepa_encoder", "jepa_wam.qwen_trunk", "jepa_wam.dit_expert"]
PRELOAD = ["lerobot_policy_jepawam.policies.jepa_wam.modeling_jepawam", "lerobot_policy_jepawam.testing.tiny",
           "lerobot.policies.pi05.modeling_pi05", "lerobot.policies.vla_jepa.modeling_vla_jepa"]


# --- backbones on disk ----------------------------------------------------------------------------


def qwen25_dir(workdir: Path, tiny: bool) -> Path:
    return workdir / ("qwen2.5-tiny" if tiny else "qwen2.5-0.5b-random-bf16")


def qwen3_vl_dir(workdir: Path, tiny: bool) -> Path:
    return workdir / ("qwen3-vl-tiny" if tiny else "qwen3-vl-2b-config")


def prepare_backbones(workdir: Path, tiny: bool) -> None:
    """Local stand-ins for the hub snapshots: a random Qwen2.5 with weights (JEPA-WAM loads them) and a Qwen3-VL
    config + processor (vla_jepa's weights are built from the config in its own process, see `_random_qwen3_vl`)."""
    workdir.mkdir(parents=True, exist_ok=True)
    qwen, qwen3_vl = qwen25_dir(workdir, tiny), qwen3_vl_dir(workdir, tiny)
    # Whole or not at all: a run killed halfway must not leave a directory that the next run reuses as complete.
    if not qwen.is_dir():
        write_atomically(qwen, lambda tmp: _write_qwen25(tmp, tiny))
    if not qwen3_vl.is_dir():
        write_atomically(qwen3_vl, lambda tmp: _write_qwen3_vl(qwen, tmp, tiny))


def _write_qwen25(directory: Path, tiny: bool) -> None:
    from lerobot.policies.vla_jepa.configuration_vla_jepa import VLAJEPAConfig
    from transformers import Qwen2Config, Qwen2Model

    from lerobot_policy_jepawam.testing.tiny import QWEN25_05B, write_tiny_qwen

    # One tokenizer serves both Qwens; train it on both prompts so neither falls apart into single bytes.
    vla_prompt = VLAJEPAConfig.prompt_template.format(instruction=TASK, actions="", e_actions="")
    write_tiny_qwen(directory, corpus=[TASK, vla_prompt])
    if not tiny:  # keep the tokenizer, replace the tiny trunk by a full-size random one
        torch.manual_seed(0)
        # In bf16, as the hub's Qwen/Qwen2.5-0.5B: JEPA-WAM then reads it into fp32 tensors of its own. An fp32 file
        # would be mapped instead and its pages, read once, would count in the RSS of every model loaded from it.
        Qwen2Model(Qwen2Config(**QWEN25_05B)).to(torch.bfloat16).save_pretrained(directory)


def _write_qwen3_vl(tokenizer_dir: Path, directory: Path, tiny: bool) -> None:
    from transformers import AutoTokenizer, Qwen3VLConfig, Qwen3VLProcessor
    from transformers.models.qwen2_vl.image_processing_qwen2_vl import Qwen2VLImageProcessor
    from transformers.models.qwen3_vl.video_processing_qwen3_vl import Qwen3VLVideoProcessor

    tokenizer = AutoTokenizer.from_pretrained(tokenizer_dir)
    tokenizer.add_tokens(QWEN3_VL_SPECIALS, special_tokens=True)
    processor = Qwen3VLProcessor(image_processor=Qwen2VLImageProcessor(**QWEN3_VL_IMAGE_PROCESSOR),
                                 tokenizer=tokenizer, video_processor=Qwen3VLVideoProcessor(),
                                 chat_template=QWEN3_VL_CHAT_TEMPLATE)
    processor.save_pretrained(directory)
    ids = dict(zip(["vision_start_token_id", "vision_end_token_id", "image_token_id", "video_token_id"],
                   tokenizer.convert_tokens_to_ids(QWEN3_VL_SPECIALS), strict=True))
    text, vision = (QWEN3_VL_TINY_TEXT, QWEN3_VL_TINY_VISION) if tiny else (QWEN3_VL_2B_TEXT, QWEN3_VL_2B_VISION)
    Qwen3VLConfig(text_config=text, vision_config=vision, tie_word_embeddings=True, **ids).save_pretrained(directory)


# --- one runnable chunk per row -------------------------------------------------------------------


@dataclass
class Case:
    run: Callable[[], torch.Tensor]  # one action chunk, or one part of it
    module: torch.nn.Module
    info: dict
    # The model's own parts, each run alone on inputs of the chunk's shapes, timed between its chunks.
    parts: dict[str, Callable[[], torch.Tensor]] = field(default_factory=dict)


def _features(setting: Setting, cameras) -> tuple[dict, dict]:
    inputs = {cam: PolicyFeature(FeatureType.VISUAL, (3, IMAGE_SIZE, IMAGE_SIZE)) for cam in cameras}
    inputs[OBS_STATE] = PolicyFeature(FeatureType.STATE, (setting.state_dim,))
    return inputs, {ACTION: PolicyFeature(FeatureType.ACTION, (setting.action_dim,))}


def _observation(cameras, setting: Setting, device: str) -> dict:
    g = torch.Generator().manual_seed(0)
    batch = {cam: torch.rand(1, 3, IMAGE_SIZE, IMAGE_SIZE, generator=g).to(device) for cam in cameras}
    batch[OBS_STATE] = torch.randn(1, setting.state_dim, generator=g).to(device)
    return batch | {"task": [TASK]}


def jepa_wam_config(setting: Setting, workdir: Path, tiny: bool, device: str, dtype: str):
    from lerobot_policy_jepawam.policies.jepa_wam.configuration_jepawam import JepaWamConfig

    preset = "tiny" if tiny else ("robotwin" if setting.name == "RoboTwin" else None)
    # The tiny preset swaps LIBERO's default camera names for its own, so tiny runs name theirs apart.
    cameras = [f"observation.images.cam{i}" for i in range(len(setting.cameras))] if tiny else list(setting.cameras)
    inputs, outputs = _features(setting, cameras)
    kwargs = dict(preset=preset, camera_keys=cameras, qwen_model=str(qwen25_dir(workdir, tiny)), vjepa_checkpoint=None,
                  device=device, input_features=inputs, output_features=outputs)
    config = JepaWamConfig(**kwargs)
    config.dtype = dtype  # after the preset, whose float32 (tiny) would otherwise replace a bfloat16 default
    return config


def compute_name(dtype: torch.dtype | None) -> str:
    """What a row computes in, from a `compute_dtype` (None: fp32)."""
    return str(dtype or torch.float32).removeprefix("torch.")


def deployed_precision(config, device: str, module: torch.nn.Module):
    """What `deploy_only` does to JEPA-WAM, done to one of its parts timed alone (`prepare_for_deployment`: LoRA
    merged, weights held in bf16 where bf16 is native), and the autocast to run it under."""
    from lerobot_policy_jepawam.policies.jepa_wam.precision import (
        compute_autocast,
        compute_dtype,
        prepare_for_deployment,
    )

    device_type = torch.device(device).type
    dtype = compute_dtype(config, device_type)
    prepare_for_deployment(module, dtype)
    return compute_autocast(dtype, device_type), compute_name(dtype)


def build_jepa_wam(setting, workdir, tiny, device, dtype, deploy_only: bool = True) -> Case:
    """As `lerobot-eval --policy.deploy_only=true` runs it, or (`deploy_only=False`) as an evaluation during
    training does: LoRA unmerged, fp32 master weights for the trained parts."""
    from lerobot_policy_jepawam.policies.jepa_wam.modeling_jepawam import JepaWamPolicy

    config = jepa_wam_config(setting, workdir, tiny, device, dtype)
    config.deploy_only = deploy_only
    policy = JepaWamPolicy(config).to(device).eval()
    batch = _observation(config.camera_keys, setting, device)
    prompt_ids, _ = policy.model.predictor.tokenize(batch["task"], torch.device(device))
    tokens = _jepa_wam_tokens(config, prompt_ids.shape[1])
    info = {"chunk_size": config.chunk_size, "qwen_tokens": tokens,
            "compute_dtype": compute_name(policy.compute_dtype), "deploy_only": deploy_only}
    return Case(lambda: policy.predict_action_chunk(batch), policy, info,
                parts=_jepa_wam_parts(policy, batch, tokens) if deploy_only else {})


def _jepa_wam_parts(policy, batch: dict, tokens: int) -> dict[str, Callable[[], torch.Tensor]]:
    """The deployed policy's encoder, Qwen trunk and DiT, as `PARTS` time them in processes of their own."""
    from lerobot_policy_jepawam.models.representation import encode_current
    from lerobot_policy_jepawam.policies.jepa_wam.modeling_jepawam import camera_frames

    model, device = policy.model, batch[OBS_STATE].device
    images, _ = camera_frames(policy.config, batch)
    qwen = _qwen_trunk(model.predictor.llm, tokens, device)
    context = torch.randn(1, policy.config.num_action_placeholders, model.predictor.hidden_size, device=device)
    state = policy._state(batch)

    def deployed(run):
        def part():
            with torch.no_grad(), policy._autocast():
                return run()
        return part

    return {"jepa_wam.vjepa_encoder": deployed(lambda: encode_current(model.encoder, images)),
            "jepa_wam.qwen_trunk": deployed(qwen),
            "jepa_wam.dit_expert": deployed(lambda: model.action_expert.sample(context, state))}


def _qwen_trunk(llm, tokens: int, device) -> Callable[[], torch.Tensor]:
    """Qwen over `tokens` random embeddings, all attended, at positions 0..tokens-1: the deployed sequence's shape."""
    embeds = torch.randn(1, tokens, llm.config.hidden_size, device=device)
    mask = torch.ones(1, tokens, dtype=torch.long, device=device)
    positions = torch.arange(tokens, device=device)[None]
    return lambda: llm(inputs_embeds=embeds, attention_mask=mask, position_ids=positions).last_hidden_state


def _jepa_wam_tokens(config, prompt_tokens: int) -> int:
    """Qwen's sequence: the prompt with V x N visual tokens spliced in, then the action placeholders."""
    from lerobot_policy_jepawam.models.vjepa import VJEPA_PRESETS

    visual = len(config.camera_keys) * VJEPA_PRESETS[config.vjepa_preset].num_patches
    return prompt_tokens + visual + config.num_action_placeholders


def build_vjepa_encoder(setting, workdir, tiny, device, dtype) -> Case:
    from lerobot_policy_jepawam.models.representation import encode_current
    from lerobot_policy_jepawam.models.vjepa import build_encoder

    config = jepa_wam_config(setting, workdir, tiny, device, dtype)
    encoder = build_encoder(config.vjepa_preset).to(device).eval().requires_grad_(False)  # frozen, as in the policy
    images = torch.rand(1, len(config.camera_keys), 3, IMAGE_SIZE, IMAGE_SIZE, device=device)
    autocast, compute = deployed_precision(config, device, encoder)

    def run():
        with torch.no_grad(), autocast:
            return encode_current(encoder, images)

    return Case(run, encoder, {"image_size": encoder.spec.img_size, "compute_dtype": compute})


def build_qwen_trunk(setting, workdir, tiny, device, dtype) -> Case:
    """The deployed Qwen (with its LoRA) over the deployed sequence length, fed embeddings directly."""
    from lerobot_policy_jepawam.models.predictor import SharedPredictor, load_qwen
    from lerobot_policy_jepawam.models.vjepa import VJEPA_PRESETS

    config = jepa_wam_config(setting, workdir, tiny, device, dtype)
    spec = VJEPA_PRESETS[config.vjepa_preset]
    llm, tokenizer = load_qwen(config.qwen_model, weights=True)
    predictor = SharedPredictor(config, llm, tokenizer, visual_dim=spec.embed_dim).to(device).eval()
    prompt_ids, _ = predictor.tokenize([TASK], torch.device(device))
    tokens = _jepa_wam_tokens(config, prompt_ids.shape[1])
    qwen = _qwen_trunk(predictor.llm, tokens, device)
    autocast, compute = deployed_precision(config, device, predictor)

    def run():
        with torch.no_grad(), autocast:
            return qwen()

    return Case(run, predictor, {"qwen_tokens": tokens, "compute_dtype": compute})


def build_dit_expert(setting, workdir, tiny, device, dtype) -> Case:
    from transformers import AutoConfig

    from lerobot_policy_jepawam.models.action_expert import FlowMatchingActionExpert

    config = jepa_wam_config(setting, workdir, tiny, device, dtype)
    hidden = AutoConfig.from_pretrained(config.qwen_model).hidden_size
    expert = FlowMatchingActionExpert(config, condition_dim=hidden).to(device).eval()
    context = torch.randn(1, config.num_action_placeholders, hidden, device=device)
    state = torch.randn(1, setting.state_dim, device=device)
    autocast, compute = deployed_precision(config, device, expert)

    def run():
        with torch.no_grad(), autocast:
            return expert.sample(context, state)

    return Case(run, expert, {"euler_steps": config.num_inference_steps, "compute_dtype": compute})


def build_pi05(setting, workdir, tiny, device, dtype) -> Case:
    from lerobot.policies.pi05.configuration_pi05 import PI05Config
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    from lerobot_policy_jepawam.testing.tiny import tiny_pi05

    inputs, outputs = _features(setting, setting.cameras)
    config = PI05Config(device=device, dtype=dtype, input_features=inputs, output_features=outputs)
    with tiny_pi05() if tiny else contextlib.nullcontext():  # pi05 hard-codes Gemma 2B / 300M and SigLIP-So400m
        policy = PI05Policy(config)
    policy.to(device).eval()
    batch = _observation(setting.cameras, setting, device)
    tokens = torch.randint(0, PI05_VOCAB, (1, config.tokenizer_max_length), device=device)
    mask = torch.zeros(1, config.tokenizer_max_length, dtype=torch.bool, device=device)
    mask[:, :PI05_PROMPT_TOKENS] = True
    batch |= {OBS_LANGUAGE_TOKENS: tokens, OBS_LANGUAGE_ATTENTION_MASK: mask}
    info = {"chunk_size": config.chunk_size, "euler_steps": config.num_inference_steps,
            "prompt_tokens": config.tokenizer_max_length, "compute_dtype": dtype}
    return Case(lambda: policy.predict_action_chunk(batch), policy, info)


def _random_qwen3_vl(tiny: bool) -> None:
    """vla_jepa calls `from_pretrained` on Qwen3-VL and V-JEPA 2; without a hub snapshot, build both from their
    configs with random weights instead (the same architectures, in this process only)."""
    from lerobot.policies.vla_jepa import modeling_vla_jepa, qwen_interface
    from transformers import AutoConfig, Qwen3VLForConditionalGeneration, VJEPA2Config, VJEPA2Model
    from transformers.models.vjepa2.video_processing_vjepa2 import VJEPA2VideoProcessor

    vjepa2 = VJEPA2Config(**(dict(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, pred_hidden_size=32,
                                  pred_num_hidden_layers=1, pred_num_attention_heads=2) if tiny else {}))

    class RandomQwen3VL:
        @staticmethod
        def from_pretrained(name, torch_dtype):
            return Qwen3VLForConditionalGeneration._from_config(AutoConfig.from_pretrained(name), dtype=torch_dtype)

    class RandomVJEPA2:
        @staticmethod
        def from_pretrained(name, torch_dtype):
            return VJEPA2Model._from_config(vjepa2, dtype=torch_dtype)

    class VJEPA2Processor:
        @staticmethod
        def from_pretrained(name):
            return VJEPA2VideoProcessor()

    qwen_interface.Qwen3VLForConditionalGeneration = RandomQwen3VL
    modeling_vla_jepa.AutoModel = RandomVJEPA2
    modeling_vla_jepa.AutoVideoProcessor = VJEPA2Processor


def build_vla_jepa(setting, workdir, tiny, device, dtype) -> Case:
    from lerobot.policies.vla_jepa.configuration_vla_jepa import VLAJEPAConfig
    from lerobot.policies.vla_jepa.modeling_vla_jepa import VLAJEPAPolicy

    _random_qwen3_vl(tiny)
    inputs, outputs = _features(setting, setting.cameras)
    small = dict(action_num_layers=2, action_num_heads=2, action_attention_head_dim=16, action_hidden_size=32,
                 predictor_depth=1) if tiny else {}
    config = VLAJEPAConfig(qwen_model_name=str(qwen3_vl_dir(workdir, tiny)), torch_dtype="float32", device=device,
                           input_features=inputs, output_features=outputs, **small)
    policy = VLAJEPAPolicy(config).to(device).eval()
    batch = _observation(setting.cameras, setting, device)
    model = policy.model
    inputs = model.qwen.build_inputs([[batch[cam][0] for cam in setting.cameras]], batch["task"],
                                     model.replace_prompt, model.embodied_replace_prompt)
    info = {"chunk_size": config.chunk_size, "euler_steps": config.num_inference_timesteps,
            "qwen_tokens": inputs["input_ids"].shape[1], "note": "Qwen3-VL runs under vla_jepa's own bf16 autocast"}
    return Case(lambda: policy.predict_action_chunk(batch), policy, info)


BUILDERS = {"jepa_wam": build_jepa_wam, "jepa_wam.trainable": functools.partial(build_jepa_wam, deploy_only=False),
            "pi05": build_pi05, "vla_jepa": build_vla_jepa,
            "jepa_wam.vjepa_encoder": build_vjepa_encoder, "jepa_wam.qwen_trunk": build_qwen_trunk,
            "jepa_wam.dit_expert": build_dit_expert}


# --- measuring, inside the child ------------------------------------------------------------------


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _rss_mb(key: str = "VmHWM") -> float:
    # VmHWM is this process's own high-water mark, starting from the imports it was forked with, VmRSS its current
    # size (Linux only, as the forkserver is Unix only).
    status = Path("/proc/self/status").read_text()
    return int(next(line for line in status.splitlines() if line.startswith(f"{key}:")).split()[1]) / 1024


def _reset_peak_rss() -> bool:
    """Restart VmHWM from the current RSS (Linux >= 4.0), so that the peak measured next is the running model's
    and not the one reached while building it."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        return False
    return True


def _weight_mb(module: torch.nn.Module) -> float:
    tensors = [*module.parameters(), *module.buffers()]
    return sum(t.numel() * t.element_size() for t in tensors) / 2**20


def _sdpa_flops(query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs) -> int:
    """QK^T and PV for every query head (GQA's shared key/value heads included)."""
    b, h, s_q, d_q = query_shape
    return 2 * b * h * s_q * key_shape[-2] * (d_q + value_shape[-1])


def _sdpa_backward_flops(grad_out_shape, query_shape, key_shape, value_shape, *args, **kwargs) -> int:
    """dQ, dK, dV and dP: twice the forward's matmuls (the recomputed scores not counted)."""
    return 2 * _sdpa_flops(query_shape, key_shape, value_shape)


# PyTorch counts SDPA only on its GPU kernels; on CPU, JEPA-WAM's and vla_jepa's attention would count as free
# while pi05's eager attention (plain matmuls) would not.
SDPA_FLOPS = {torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: _sdpa_flops,
              torch.ops.aten._scaled_dot_product_flash_attention_for_cpu_backward: _sdpa_backward_flops}


def measure(case: Case, device: str, warmup: int, repeats: int, start_rss: float) -> dict:
    build_peak = _rss_mb()
    since_build = _reset_peak_rss()
    with FlopCounterMode(display=False, custom_mapping=SDPA_FLOPS) as counter:
        case.run()
    for _ in range(warmup):
        case.run()
        for part in case.parts.values():
            part()
    times, part_times = [], {name: [] for name in case.parts}
    for _ in range(repeats):
        times.append(_time_ms(case.run, device))
        for name, part in case.parts.items():  # interleaved, so that the machine's drift hits both alike
            part_times[name].append(_time_ms(part, device))
    median, flops = statistics.median(times), counter.get_total_flops()
    result = {"median_ms": median, "min_ms": min(times), "max_ms": max(times), "times_ms": times,
              "gflop": flops / 1e9, "gflops_per_s": flops / 1e9 / (median / 1e3), "weight_mb": _weight_mb(case.module),
              "peak_rss_mb": _rss_mb(), "peak_rss_since": "built" if since_build else "start",
              "build_peak_rss_mb": build_peak, "start_rss_mb": start_rss, "threads": torch.get_num_threads(),
              **case.info}
    if device.startswith("cuda"):
        result["peak_cuda_mb"] = torch.cuda.max_memory_allocated() / 2**20
    if case.parts:
        result["parts_in_process_ms"] = {name: statistics.median(t) for name, t in part_times.items()}
    return result


def _time_ms(run: Callable[[], torch.Tensor], device: str) -> float:
    _sync(device)
    start = time.perf_counter()
    run()
    _sync(device)
    return (time.perf_counter() - start) * 1e3


def run_task(task: dict) -> dict:
    workdir, tiny, device = Path(task["workdir"]), task["tiny"], task["device"]
    torch.manual_seed(0)
    if task["model"] == "prepare":
        prepare_backbones(workdir, tiny)
        return {}
    start_rss = _rss_mb("VmRSS")  # the interpreter and the libraries, before any model
    case = BUILDERS[task["model"]](SETTINGS[task["views"]], workdir, tiny, device, task["dtype"])
    return measure(case, device, task["warmup"], task["repeats"], start_rss)


def _child(conn, task: dict) -> None:
    try:
        conn.send(run_task(task))
    except Exception as err:  # any failure becomes the row's "unavailable: ..." reason
        conn.send({"error": f"{type(err).__name__}: {err}"[:300]})
    finally:
        conn.close()


# --- orchestration, in the parent -----------------------------------------------------------------


def run_child(task: dict) -> dict:
    """One model per fresh process, forked from a server that has only imported the libraries: its RSS and
    allocator start from the imports alone, and no child pays the imports again."""
    ctx = multiprocessing.get_context("forkserver")
    receiver, sender = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(sender, task))
    proc.start()
    sender.close()  # so that a child killed before it answers (e.g. out of memory) reads as EOF here
    try:
        result = receiver.recv()
    except EOFError:
        result = None
    proc.join()
    if result is None:
        hint = " (SIGKILL: out of memory? full-size pi05 needs ~17 GB)" if proc.exitcode == -9 else ""
        result = {"error": f"the process died with exit code {proc.exitcode}{hint}"}
    return result


def add_ratios(rows: list[dict]) -> dict:
    """Ratio of every row to pi05 in the same setting, and deployed JEPA-WAM over the sum of its parts."""
    summary = {}
    by_key = {(r["model"], r["views"]): r for r in rows if "median_ms" in r}
    for views in sorted({r["views"] for r in rows}):
        pi05 = by_key.get(("pi05", views))
        for row in (r for r in rows if r["views"] == views and "median_ms" in r):
            row["ratio_to_pi05"] = row["median_ms"] / pi05["median_ms"] if pi05 else None
        parts = [by_key.get((p, views)) for p in PARTS]
        deployed = by_key.get(("jepa_wam", views))
        if deployed and all(parts):
            total = sum(p["median_ms"] for p in parts)
            in_process = sum(deployed["parts_in_process_ms"].values())
            summary[views] = {"sum_of_parts_ms": total, "deployed_over_parts": deployed["median_ms"] / total,
                              "sum_of_parts_in_process_ms": in_process,
                              "deployed_over_parts_in_process": deployed["median_ms"] / in_process,
                              "deployed_over_pi05": deployed.get("ratio_to_pi05"),
                              "rss_over_weights": deployed["peak_rss_mb"] / deployed["weight_mb"],
                              "rss_over_weights_without_libraries":
                                  (deployed["peak_rss_mb"] - deployed["start_rss_mb"]) / deployed["weight_mb"]}
    return summary


def _cell(row: dict, key: str, fmt: str) -> str:
    value = row.get(key)
    return "-" if value is None else format(value, fmt)


def format_table(header: str, rows: list[dict], summary: dict) -> str:
    columns = ["model", "views", "compute", "median ms", "min-max ms", "x pi05", "GFLOP", "GFLOP/s", "peak RSS MB",
               "build peak MB", "weight MB"]
    lines = [header, " | ".join(columns)]
    for r in rows:
        if "error" in r:
            lines.append(f"{r['model']} | {r['views']} | unavailable: {r['error']}")
            continue
        lines.append(" | ".join([
            r["model"], str(r["views"]), r.get("compute_dtype", "-"), _cell(r, "median_ms", ".1f"),
            f"{r['min_ms']:.1f}-{r['max_ms']:.1f}", _cell(r, "ratio_to_pi05", ".3f"), _cell(r, "gflop", ".4g"),
            _cell(r, "gflops_per_s", ".4g"), _cell(r, "peak_rss_mb", ".0f"), _cell(r, "build_peak_rss_mb", ".0f"),
            _cell(r, "weight_mb", ".0f"),
        ]))
    lines += sorted({f"{r['model']}: {r['note']}" for r in rows if "note" in r})
    reference = "; ".join(f"{k}: {v}" for k, v in ISSUE_REFERENCE_S.items())
    lines.append(f"issue's one-core reference, s per chunk: {reference}")
    for views, s in summary.items():
        pi05 = "-" if s["deployed_over_pi05"] is None else f"{s['deployed_over_pi05']:.3f}"
        target = " (target <= 0.47)" if views == 2 else ""
        lines.append(f"{views} views: jepa_wam / pi05 = {pi05}{target}; "
                     f"jepa_wam / sum of parts ({s['sum_of_parts_ms']:.1f} ms) = {s['deployed_over_parts']:.3f} "
                     f"(target <= 0.95), timed between its chunks in its process "
                     f"({s['sum_of_parts_in_process_ms']:.1f} ms) = {s['deployed_over_parts_in_process']:.3f}; "
                     f"peak RSS / weights = {s['rss_over_weights']:.2f} (target <= 1.2; "
                     f"{s['rss_over_weights_without_libraries']:.2f} without the RSS of the libraries before building)")
    return "\n".join(lines)


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, nargs="+", default=[2, 3], choices=sorted(SETTINGS))
    parser.add_argument("--models", nargs="+", default=MODELS + PARTS, choices=MODELS + PARTS)
    parser.add_argument("--warmup", type=int, default=1, help="untimed chunks after the FLOP-counting one")
    parser.add_argument("--repeats", type=int, default=3,
                        help="timed chunks; on 2 CPU cores a full-size pi05 chunk takes over a minute and the "
                        "default full run about an hour")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"],
                        help="JEPA-WAM's and pi05's --policy.dtype: for JEPA-WAM, where bf16 is native (CUDA, "
                        "AMX/AVX-512 BF16 CPUs), bf16 autocast and its frozen weights held in bf16; bf16 weights "
                        "for pi05")
    parser.add_argument("--json", type=Path, help="write the rows and ratios here")
    parser.add_argument("--tiny", action="store_true", help="tiny models: validates the script in seconds")
    parser.add_argument("--workdir", type=Path, default=Path(tempfile.gettempdir()) / "jepawam_latency",
                        help="where the random backbones are written once and reused")
    return parser.parse_args(argv)


def main(argv=None) -> None:
    from lerobot_policy_jepawam.policies.jepa_wam.precision import describe_cpu

    args = parse_args(argv)
    if args.repeats < 1 or args.warmup < 0:
        sys.exit("--repeats must be at least 1 and --warmup at least 0")
    multiprocessing.set_forkserver_preload(PRELOAD)
    base = dict(workdir=str(args.workdir), tiny=args.tiny, device=args.device, dtype=args.dtype)
    prepared = run_child(base | {"model": "prepare"})
    if "error" in prepared:
        sys.exit(f"could not write the random backbones: {prepared['error']}")
    rows = []
    for views in args.views:
        for model in args.models:
            task = base | {"model": model, "views": views, "warmup": args.warmup, "repeats": args.repeats}
            start = time.perf_counter()
            rows.append({"model": model, "views": views, "setting": SETTINGS[views].name} | run_child(task))
            print(f"done: {model}, {views} views, in {time.perf_counter() - start:.0f} s", file=sys.stderr, flush=True)
    summary = add_ratios(rows)
    header = (f"random initialisation{' (TINY models)' if args.tiny else ''}, batch 1, {args.dtype}, "
              f"torch {torch.__version__}, device {args.device}, {torch.get_num_threads()} threads, "
              f"warmup {args.warmup}, repeats {args.repeats}; {describe_cpu()}")
    print(format_table(header, rows, summary))
    if args.json:
        meta = {"header": header, "torch": torch.__version__, "device": args.device, "dtype": args.dtype,
                "threads": torch.get_num_threads(), "tiny": args.tiny, "random_init": True,
                "issue_reference_one_core_s": ISSUE_REFERENCE_S}
        args.json.write_text(json.dumps({"meta": meta, "rows": rows, "summary": summary}, indent=2))


if __name__ == "__main__":
    main()
