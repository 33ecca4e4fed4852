"""Why the policy computes in bf16 on a CPU only where the CPU multiplies bf16 in hardware.

    PYTHONPATH=src python -m benchmarks.half_precision --repeats 3

Times the full-size policy's largest matmuls (Qwen2.5-0.5B's MLP and V-JEPA ViT-L's, at the tokens of one
two-view step) in fp32, under bf16 autocast over fp32 weights (training), and on weights held in bf16
(`precision.hold_frozen_weights`, deployment), alternating the three, and prints each one's ratio to fp32
beside what `precision.cpu_has_native` decides for this CPU.
"""

import argparse
import time

import torch
from torch import nn

from lerobot_policy_jepawam.policies.jepa_wam.precision import describe_cpu

from .spread import spread

# (name, tokens, in features, out features): one step's two views of 24x24 patches, with the instruction and the
# 64 action placeholders for Qwen.
SHAPES = [("Qwen2.5-0.5B MLP up", 2 * 576 + 96, 896, 4864), ("ViT-L/16 MLP fc1", 2 * 576, 1024, 4096)]


def seconds(call, calls: int) -> float:
    call()
    start = time.perf_counter()
    for _ in range(calls):
        call()
    return (time.perf_counter() - start) / calls


def variants(tokens: int, d_in: int, d_out: int) -> dict:
    layer, x = nn.Linear(d_in, d_out), torch.randn(tokens, d_in)
    held, x_bf16 = nn.Linear(d_in, d_out).to(torch.bfloat16), x.to(torch.bfloat16)

    def autocast():
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return layer(x)

    return {"fp32": lambda: layer(x), "bf16 autocast": autocast, "bf16 weights": lambda: held(x_bf16)}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--calls", type=int, default=10, help="calls per timing")
    args = parser.parse_args(argv)
    print(f"{describe_cpu()}; torch {torch.__version__}, {torch.get_num_threads()} threads; "
          f"torch's own bf16 check: {torch.ops.mkldnn._is_mkldnn_bf16_supported()}")
    print(f"{'matmul':<22}{'tokens':>7}  {'variant':<14}{'ms, median (min-max)':>24}{'x fp32':>18}")
    with torch.inference_mode():
        for name, tokens, d_in, d_out in SHAPES:
            calls = variants(tokens, d_in, d_out)
            times = {variant: [] for variant in calls}
            for _ in range(args.repeats):
                for variant, call in calls.items():
                    times[variant].append(seconds(call, args.calls) * 1e3)
            for variant, ms in times.items():
                ratios = [t / f for t, f in zip(ms, times["fp32"], strict=True)]
                print(f"{name:<22}{tokens:>7}  {variant:<14}{spread(ms):>24}{spread(ratios):>18}")


if __name__ == "__main__":
    main()
