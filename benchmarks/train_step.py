"""Training step of JEPA-WAM with and without the frozen-feature cache: same policy, same batches, same run.

    PYTHONPATH=src python -m benchmarks.train_step --size quickstart full --json train_step.json

Each step is timed from the DataLoader to the optimizer update (decoding, preprocessing, forward, backward, AdamW),
since the cache also spares the decoding of the t+δ frames. Weights are random (`--size full` writes a random
Qwen2.5-0.5B as the latency benchmark does); `--size tiny` checks the plumbing in seconds (tests/test_benchmarks.py).
"""

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from .latency import SDPA_FLOPS, compute_name, prepare_backbones, qwen25_dir

LIBERO_CAMERAS = ["observation.images.image", "observation.images.image2"]
# (image size of the camera frames, batch size, policy overrides) per size
SIZES = {
    "tiny": (48, 2, dict(vjepa_preset="vit_tiny", lora_rank=4, lora_alpha=8, action_placeholder_token_id=100,
                         transition_hidden_dim=32, action_expert_layers=2, action_expert_heads=2,
                         action_expert_head_dim=16, action_expert_hidden_size=32, num_future_tokens=4, chunk_size=4,
                         n_action_steps=2, future_offset=3)),
    "quickstart": (96, 32, dict(preset="tiny", camera_keys=["observation.images.front", "observation.images.side"])),
    "full": (256, 1, dict()),  # the paper's LIBERO model; LIBERO frames are 256 px
}
STATE_DIM, ACTION_DIM, FPS = 8, 7, 10
REPO_ID = "local/train_step"  # `write_dataset`'s


def noise(rng: np.random.Generator, frame: int, size: int) -> np.ndarray:
    return rng.integers(0, 255, (size, size, 3), dtype=np.uint8)


def write_dataset(root: Path, cameras: list[str], image_size: int, frames: int, image=noise) -> Path:
    """One episode of `frames` frames, each camera's `image(rng, frame, image_size)` stored as a PNG in the parquet
    files."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {cam: {"dtype": "image", "shape": (image_size, image_size, 3), "names": ["height", "width", "channels"]}
                for cam in cameras}
    features["observation.state"] = {"dtype": "float32", "shape": (STATE_DIM,), "names": None}
    features["action"] = {"dtype": "float32", "shape": (ACTION_DIM,), "names": None}
    ds = LeRobotDataset.create(REPO_ID, fps=FPS, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for i in range(frames):
        frame = {cam: image(rng, i, image_size) for cam in cameras}
        ds.add_frame(frame | {"observation.state": rng.standard_normal(STATE_DIM).astype(np.float32),
                              "action": rng.uniform(-1, 1, ACTION_DIM).astype(np.float32),
                              "task": "put the black bowl on the plate"})
    ds.save_episode()
    ds.finalize()
    return root


def time_steps(policy, preprocessor, dataset, batch_size: int, steps: int, warmup: int) -> tuple[list[float], float]:
    """Seconds per optimizer step over the same frames in the same order for every call, and the forward and
    backward FLOPs of one step (counted on an extra, untimed first batch)."""
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=0, drop_last=True)
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=1e-5)
    batches, times = iter(loader), []

    def step():
        batch = next(batches)
        for cam in policy.config.camera_keys:  # as lerobot-train converts them
            batch[cam] = batch[cam].float() / 255.0
        loss, _ = policy.forward(preprocessor(batch))
        loss.backward()

    with FlopCounterMode(display=False, custom_mapping=SDPA_FLOPS) as counter:
        step()
    optimizer.zero_grad(set_to_none=True)
    for _ in range(warmup + steps):
        start = time.perf_counter()
        step()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        times.append(time.perf_counter() - start)
    return times[warmup:], counter.get_total_flops()


def run(size: str, workdir: Path, steps: int, warmup: int, dtype: str) -> dict:
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy, make_policy_config, make_pre_post_processors

    from lerobot_policy_jepawam.cli.cache import frame_batches
    from lerobot_policy_jepawam.data.feature_cache import build
    from lerobot_policy_jepawam.testing.tiny import write_tiny_qwen

    image_size, batch_size, overrides = SIZES[size]
    overrides = {"camera_keys": LIBERO_CAMERAS} | overrides
    cameras = overrides["camera_keys"]
    frames = batch_size * (1 + warmup + steps)
    root = Path(tempfile.mkdtemp(dir=workdir, prefix=f"train_step_{size}_"))
    data = write_dataset(root / "data", cameras, image_size, frames)
    if size == "full":
        prepare_backbones(workdir, tiny=False)
        qwen = qwen25_dir(workdir, tiny=False)
    else:
        qwen = write_tiny_qwen(root / "qwen", corpus=["put the black bowl on the plate"],  # as the quickstart's
                               hidden_size=128 if size == "quickstart" else 64, init_std=0.3)
    cfg = make_policy_config("jepa_wam", qwen_model=str(qwen), vjepa_checkpoint=None, device="cpu", dtype=dtype,
                             **overrides)
    meta = LeRobotDataset(REPO_ID, root=data).meta
    torch.manual_seed(0)
    policy = make_policy(cfg, ds_meta=meta).train()
    preprocessor, _ = make_pre_post_processors(cfg, dataset_stats=meta.stats)

    live = LeRobotDataset(REPO_ID, root=data, delta_timestamps=resolve_delta_timestamps(cfg, meta),
                          return_uint8=True)
    # What `jepawam-cache` does, with the policy's own (random) encoder instead of a checkpoint's.
    plan = cfg.cache_plan(policy.model.encoder)
    start = time.perf_counter()
    cache = build(root / "cache", plan.describe(meta), plan.encoder,
                  frame_batches(live, preprocessor, plan, batch_size, num_workers=0), shard_size=frames,
                  show_progress=False)
    build_s = time.perf_counter() - start

    on_the_fly = time_steps(policy, preprocessor, live, batch_size, steps, warmup)
    cfg.feature_cache = str(cache)  # the same policy object and weights, now reading the cache
    cached_data = LeRobotDataset(REPO_ID, root=data,
                                 delta_timestamps=resolve_delta_timestamps(cfg, meta), return_uint8=True)
    cached = time_steps(policy, preprocessor, cached_data, batch_size, steps, warmup)
    row = {"size": size, "batch_size": batch_size, "steps": steps, "threads": torch.get_num_threads(),
           "compute_dtype": compute_name(policy.compute_dtype),
           "cache_build_s_per_frame": build_s / frames}
    for name, (times, flops) in (("on_the_fly", on_the_fly), ("cached", cached)):
        median = statistics.median(times)
        row[name] = {"median_s": median, "min_s": min(times), "max_s": max(times), "samples_per_s": batch_size / median,
                     "gflop": flops / 1e9}
    row["ratio"] = row["cached"]["median_s"] / row["on_the_fly"]["median_s"]
    # What the cache can save at most, if both steps ran at the same FLOP/s.
    row["flop_ratio"] = row["cached"]["gflop"] / row["on_the_fly"]["gflop"]
    return row


def main(argv=None) -> None:
    from lerobot_policy_jepawam.policies.jepa_wam.precision import describe_cpu

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", nargs="+", choices=list(SIZES), default=["quickstart", "full"])
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--dtype", choices=["float32", "bfloat16"], default="float32",
                        help="--policy.dtype: bf16 autocast (and frozen weights held in bf16) where it is native")
    parser.add_argument("--workdir", type=Path, default=Path(tempfile.gettempdir()) / "jepawam_latency")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    args.workdir.mkdir(parents=True, exist_ok=True)
    rows = [run(size, args.workdir, args.steps, args.warmup, args.dtype) for size in args.size]
    print(f"JEPA-WAM training step, random initialisation, CPU, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads, computing in {rows[0]['compute_dtype']}; "
          f"target: cached <= 0.6x on the fly; {describe_cpu()}")
    print(f"{'size':<11}{'batch':>6}{'on the fly s':>14}{'cached s':>10}{'ratio':>7}{'GFLOP fly':>11}{'cached':>8}"
          f"{'FLOP ratio':>12}{'samples/s fly':>15}{'cached':>8}{'cache build s/frame':>21}")
    for r in rows:
        fly, cached = r["on_the_fly"], r["cached"]
        print(f"{r['size']:<11}{r['batch_size']:>6}{fly['median_s']:>14.3f}{cached['median_s']:>10.3f}{r['ratio']:>7.2f}"
              f"{fly['gflop']:>11.0f}{cached['gflop']:>8.0f}{r['flop_ratio']:>12.2f}{fly['samples_per_s']:>15.2f}"
              f"{cached['samples_per_s']:>8.2f}{r['cache_build_s_per_frame']:>21.3f}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
