"""The precision JEPA-WAM computes in, decided from the hardware: which CPUs multiply half-precision matrices
natively (where bf16 pays; elsewhere it is emulated and slower than fp32), the autocast that follows, and how frozen
and deployed weights are held in that precision. Benchmarks print `describe_cpu()` in their header."""

import ctypes
import sys
from contextlib import nullcontext, suppress
from functools import cache
from pathlib import Path

import torch
from peft import PeftModel
from torch import nn

from lerobot_policy_jepawam.policies.jepa_wam.configuration_jepawam import JepaWamConfig

# The CPU flags of hardware half-precision matmuls: x86's AMX and AVX-512 extensions, Arm's BF16 and FP16. torch's
# own check (`torch.ops.mkldnn._is_mkldnn_bf16_supported`) says yes on any AVX-512 CPU, where oneDNN emulates bf16.
NATIVE_CPU_FLAGS = {torch.bfloat16: ("amx_bf16", "avx512_bf16", "bf16"),
                    torch.float16: ("amx_fp16", "avx512_fp16", "asimdhp")}


@cache
def cpu_flags(cpuinfo: Path = Path("/proc/cpuinfo")) -> frozenset[str]:
    """The CPU's feature flags as Linux lists them (x86 `flags`, Arm `Features`); empty where it does not."""
    try:
        lines = cpuinfo.read_text().splitlines()
    except OSError:
        return frozenset()
    return frozenset(flag for line in lines if line.startswith(("flags", "Features"))
                     for flag in line.partition(":")[2].split())


def cpu_has_native(dtype: torch.dtype) -> bool:
    """Whether this CPU multiplies `dtype` matrices in hardware: there they run several times faster than fp32;
    elsewhere emulated half precision is slower than fp32 (`benchmarks/half_precision.py` measures both)."""
    return not cpu_flags().isdisjoint(NATIVE_CPU_FLAGS[dtype])


def describe_cpu() -> str:
    """One line for a benchmark's header: the half-precision flags present and what the policy makes of them."""
    flags = cpu_flags()
    present = ", ".join(f"{f} {'yes' if f in flags else 'no'}" for f in NATIVE_CPU_FLAGS[torch.bfloat16])
    return f"CPU {present}: bf16 {'native' if cpu_has_native(torch.bfloat16) else 'emulated, so the policy runs fp32'}"


def compute_dtype(config: JepaWamConfig, device_type: str) -> torch.dtype | None:
    """The half precision the policy computes in: `dtype` on CUDA and on CPUs that compute in it natively; None
    means fp32 (and leaves any autocast of the caller's, e.g. lerobot-train's, in charge)."""
    if config.dtype == "float32":
        return None
    dtype = getattr(torch, config.dtype)
    if device_type == "cuda" or (device_type == "cpu" and cpu_has_native(dtype)):
        return dtype
    return None


def compute_autocast(dtype: torch.dtype | None, device_type: str):
    return nullcontext() if dtype is None else torch.autocast(device_type, dtype=dtype)


def hold_frozen_weights(module: nn.Module, dtype: torch.dtype | None) -> None:
    """Where the policy computes in bf16, store the weights of its frozen Linear/Conv layers (V-JEPA, Qwen's base
    under LoRA) in bf16. Autocast rounds them to bf16 on every call anyway, so no result changes; what goes is that
    per-call cast and half of their memory. Norms, embeddings and trained weights stay fp32. Only bf16: a weight
    held in it equals its fp32 original as the feature cache's fingerprint rounds it (`encoder_fingerprint`)."""
    if dtype is not torch.bfloat16:
        return
    for layer in module.modules():
        own = list(layer.parameters(recurse=False))
        if isinstance(layer, (nn.Linear, nn.Conv2d, nn.Conv3d)) and own and not any(p.requires_grad for p in own):
            layer.to(dtype)


def prepare_for_deployment(module: nn.Module, compute: torch.dtype | None) -> None:
    """`deploy_only`, once the trained weights are final: merge LoRA into Qwen's base weights (one matmul per
    projection instead of three; a quarter of Qwen's time in bf16 on a CPU), then freeze everything and hold every
    weight matrix in `compute` precision, so that the DiT's fp32 masters are neither cast on every chunk nor kept."""
    for lora in [m for m in module.modules() if isinstance(m, PeftModel)]:
        lora.merge_adapter()
    module.requires_grad_(False)
    hold_frozen_weights(module, compute)
    _return_freed_memory()


def _return_freed_memory() -> None:
    """glibc keeps the heap pages freed by the fp32 weights now held in bf16 and by the loaded checkpoint (~0.4 GB at
    full size); hand them back to the OS, so that the deployed policy's RSS is its weights."""
    if sys.platform == "linux":
        with suppress(OSError):  # not glibc (e.g. musl)
            ctypes.CDLL("libc.so.6").malloc_trim(0)
