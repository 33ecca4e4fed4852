"""lerobot-train's step with the feature cache at 480-px frames (LeRobot's stock MetaWorld render) and 128-px ones,
its DataLoader worker decoding each sample's camera frames (LeRobot's read, as before `data/camera_reads.py`) or none
(camera-free), side by side in one run.

    PYTHONPATH=src python -m benchmarks.camera_reads --json camera_reads.json

The quickstart's model (`--policy.preset=tiny`: vit_tiny_96 and a 128-wide 2-layer Qwen, random) on one camera,
batch 32 and one spawned DataLoader worker, as docs/metaworld.md trained at the stock render (0.76 s a step at 480 px
against 0.49 s at 128). Each frame size gets 256 synthetic render-like frames (smooth shading, two moving blocks,
sensor noise), stored as PNGs in the parquet files as MetaWorld's demonstrations are, and its feature cache, built by
jepawam-cache's own code. Then, `--repeats` times, lerobot-train runs `--steps` steps for every (frame size, read),
the order reversed every other repeat; a step is its logged update time plus its wait for data, averaged over the
`--log_freq` windows after the first (`delta_queries.lerobot_train_step_seconds`). Both reads take the action chunk
from its column (`compat/delta_queries.py`). About 12 runs of 30 s on 2 idle cores.
"""

import argparse
import json
import os
import tempfile
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import torch

from .delta_queries import lerobot_train_code, lerobot_train_step_seconds
from .spread import spread
from .train_step import REPO_ID, write_dataset

CAMERA = "observation.image"  # MetaWorld's one camera, as LeRobot names it
TASK = "put the black bowl on the plate"  # `train_step.write_dataset`'s
READS = {"lerobot": lerobot_train_code(camera_reads=False), "camera_free": None}


def render_like(rng: np.random.Generator, frame: int, size: int) -> np.ndarray:
    """A frame that PNG compresses and decodes more like a simulator's render than noise does."""
    y, x = np.mgrid[0:size, 0:size] / size
    image = np.stack([90 + 60 * y, 110 + 40 * x, 150 - 40 * y], axis=-1)
    for k, colour in enumerate(([200, 40, 40], [40, 160, 60])):
        cx, cy = 0.5 + 0.3 * np.sin(0.05 * frame + 2 * k), 0.6 + 0.2 * np.cos(0.04 * frame + k)
        image[(abs(x - cx) < 0.08) & (abs(y - cy) < 0.06)] = colour
    return (image + rng.normal(0, 3, image.shape)).clip(0, 255).astype(np.uint8)


def policy_flags(workdir: Path) -> dict[str, str]:
    from lerobot_policy_jepawam.testing.tiny import write_tiny_qwen, write_tiny_vjepa

    backbones = workdir / "backbones"
    qwen = write_tiny_qwen(backbones / "qwen", corpus=[TASK], hidden_size=128, init_std=0.3)
    vjepa = write_tiny_vjepa(backbones / "vjepa.pt", preset="vit_tiny_96")
    return {"preset": "tiny", "camera_keys": json.dumps([CAMERA]), "qwen_model": str(qwen),
            "vjepa_checkpoint": str(vjepa), "device": "cpu"}


def prepare(size: int, frames: int, policy: dict[str, str], workdir: Path) -> list[str]:
    """The dataset of `size`-px frames and its feature cache -> lerobot-train's flags for it."""
    from lerobot.configs.default import DatasetConfig
    from lerobot.policies.factory import make_policy_config

    from lerobot_policy_jepawam.cli.cache import CacheConfig, cache

    root = workdir / f"{size}px"
    data = write_dataset(root / "data", [CAMERA], size, frames, image=render_like)
    config = make_policy_config("jepa_wam", **(policy | {"camera_keys": [CAMERA]}))
    cache(CacheConfig(dataset=DatasetConfig(repo_id=REPO_ID, root=str(data)), cache_dir=root / "cache", policy=config,
                      batch_size=32, num_workers=0))
    return ["--policy.type=jepa_wam", *(f"--policy.{k}={v}" for k, v in policy.items()),
            "--policy.push_to_hub=false", f"--policy.feature_cache={root / 'cache'}", f"--dataset.repo_id={REPO_ID}",
            f"--dataset.root={data}", "--save_checkpoint=false", "--num_workers=1", "--seed=1", "--wandb.enable=false"]


def main(argv=None) -> None:
    from lerobot_policy_jepawam.policies.jepa_wam.precision import describe_cpu

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[480, 128], help="frame sizes, px")
    parser.add_argument("--frames", type=int, default=256, help="frames of each dataset")
    parser.add_argument("--batch_size", type=int, default=32)
    parser.add_argument("--steps", type=int, default=20, help="of each lerobot-train run")
    parser.add_argument("--log_freq", type=int, default=5, help="steps a logged window averages")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--workdir", type=Path, default=None, help="default: a temporary directory")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="camera_reads_"))
    workdir.mkdir(parents=True, exist_ok=True)

    policy = policy_flags(workdir)
    flags = {size: prepare(size, args.frames, policy, workdir) for size in args.sizes}
    runs = [(size, read) for size in args.sizes for read in READS]
    seconds = {run: [] for run in runs}
    for repeat in range(args.repeats):
        for size, read in runs if repeat % 2 == 0 else runs[::-1]:
            out = Path(tempfile.mkdtemp(dir=workdir)) / "train"
            seconds[size, read].append(lerobot_train_step_seconds(
                [*flags[size], f"--batch_size={args.batch_size}", f"--steps={args.steps}",
                 f"--log_freq={args.log_freq}", f"--output_dir={out}"], READS[read]))
            print(f"  {size} px, {read}: {seconds[size, read][-1]:.3f} s a step", flush=True)

    print(f"lerobot-train with the feature cache (jepa_wam preset tiny, random; batch {args.batch_size}, one "
          f"DataLoader worker; {args.steps} steps, {args.log_freq}-step windows after the first), {args.repeats} runs "
          f"each: median (min-max); torch {torch.__version__}, {torch.get_num_threads()} threads; {describe_cpu()}")
    print(f"{'frames':<8}{'LeRobot read s':>22}{'camera-free s':>22}{'camera-free / LeRobot':>26}")
    rows = []
    for size in args.sizes:
        lerobot, free = seconds[size, "lerobot"], seconds[size, "camera_free"]
        ratio = [f / r for f, r in zip(free, lerobot, strict=True)]
        print(f"{f'{size} px':<8}{spread(lerobot):>22}{spread(free):>22}{spread(ratio):>26}")
        rows.append({"size": size, "lerobot_s": lerobot, "camera_free_s": free, "ratio": ratio})
    smallest = min(args.sizes)
    for size in (s for s in args.sizes if s != smallest):
        per_read = [spread([a / b for a, b in zip(seconds[size, read], seconds[smallest, read], strict=True)])
                    for read in READS]
        print(f"{size} px / {smallest} px: LeRobot read {per_read[0]}, camera-free {per_read[1]}")
    if args.json:
        args.json.write_text(json.dumps({"cpu": describe_cpu(), "batch_size": args.batch_size, "steps": args.steps,
                                         "log_freq": args.log_freq, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
