"""The action chunk read from its column (`delta_queries`) against LeRobot 0.6.1's whole-row read, on a quickstart's
own dataset and training run.

    PYTHONPATH=src python -m benchmarks.delta_queries --quickstart outputs/quickstart --repeats 3 --train_steps 100

Per sample: `LeRobotDataset.__getitem__` with the policy's action chunk, over the same 200 samples under each read,
alternating, `--repeats` times; the images each read decodes are counted. Per training step: the quickstart's own
`lerobot-train` (feature cache, batch 32, one DataLoader worker; its frames decoded, as before
`data/camera_reads.py`, which leaves the column read no image to spare) for `--train_steps` steps under each read,
alternating, `--repeats` times; a step is its logged update time plus its wait for data, averaged over the log
windows after the first.
"""

import argparse
import random
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from unittest import mock

import torch
from datasets.features import Image
from lerobot.datasets.dataset_reader import DatasetReader
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.utils.constants import ACTION

from lerobot_policy_jepawam.cli.common import BIN
from lerobot_policy_jepawam.cli.quickstart import BENCHMARKS, QWEN_DIR, VJEPA_FILE
from lerobot_policy_jepawam.compat.delta_queries import LEROBOT_QUERY, query_columns
from lerobot_policy_jepawam.policies.jepa_wam.configuration_jepawam import JepaWamConfig
from lerobot_policy_jepawam.policies.jepa_wam.precision import describe_cpu

from .spread import spread

REPO_ID = BENCHMARKS["jepawam_fetch"].repo_id


def lerobot_train_code(column_read: bool = True, camera_reads: bool = True) -> str | None:
    """`python -c` code that runs lerobot-train with the plugin's own dataset reads switched off where asked; None:
    both on, the console script. Without the column read the jepa_wam config installs nothing, so the spawned
    DataLoader worker, which unpickles the reader as LeRobot pickles it, keeps LeRobot's read, and reads the cameras
    too (`data/camera_reads.py` acts through that unpickling). Without `camera_reads` the policy marks nothing."""
    lines = []
    if not column_read:
        lines += ["from lerobot_policy_jepawam.compat import delta_queries", "delta_queries.install = lambda: None"]
    if not camera_reads:
        lines += ["from lerobot_policy_jepawam.data import camera_reads",
                  "camera_reads.read_no_cameras = lambda dataset_meta: None"]
    return "\n".join([*lines, "from lerobot.scripts.lerobot_train import main", "main()"]) if lines else None


def time_samples(dataset: LeRobotDataset, indices: list[int], query) -> tuple[float, float]:
    """ms per sample and images decoded per sample under `query`."""
    with (mock.patch.object(DatasetReader, "_query_hf_dataset", query),
          mock.patch.object(Image, "decode_example", autospec=True, side_effect=Image.decode_example) as decode):
        start = time.perf_counter()
        for i in indices:
            dataset[i]
        elapsed = time.perf_counter() - start
    return elapsed / len(indices) * 1e3, decode.call_count / len(indices)


def lerobot_train_step_seconds(flags: list[str], code: str | None = None) -> float:
    """Seconds per step of one lerobot-train run with `flags` (through `python -c code` where given): a step is its
    logged update time plus its wait for data, averaged over the log windows after the first."""
    command = [sys.executable, "-c", code, *flags] if code else [str(BIN / "lerobot-train"), *flags]
    run = subprocess.run(command, capture_output=True, text=True)
    if run.returncode:
        raise SystemExit(f"{' '.join(command)}\n{run.stderr[-4000:]}")
    windows = [float(u) + float(d) for u, d in re.findall(r"updt_s:([\d.]+) data_s:([\d.]+)", run.stderr)]
    if len(windows) < 2:
        raise SystemExit(f"{' '.join(command)} logged {len(windows)} windows (--log_freq); at least 2 are needed")
    return statistics.mean(windows[1:])


def train_step_seconds(quickstart: Path, steps: int, released: bool, workdir: Path) -> float:
    backbones = quickstart / "backbones"
    flags = ["--policy.type=jepa_wam", "--policy.preset=tiny", "--policy.device=cpu", "--policy.push_to_hub=false",
             f"--policy.qwen_model={backbones / QWEN_DIR}", f"--policy.vjepa_checkpoint={backbones / VJEPA_FILE}",
             f"--dataset.repo_id={REPO_ID}", f"--dataset.root={quickstart / 'data'}", "--dataset.video_backend=pyav",
             f"--policy.feature_cache={quickstart / 'features'}", f"--steps={steps}", "--batch_size=32",
             "--save_checkpoint=false", "--log_freq=25", "--num_workers=1", "--seed=1",
             "--wandb.enable=false", f"--output_dir={tempfile.mkdtemp(dir=workdir)}/train"]
    # Both reads decode the cameras, as before `camera_reads`, which would spare the images either read decodes.
    return lerobot_train_step_seconds(flags, lerobot_train_code(column_read=not released, camera_reads=False))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quickstart", type=Path, required=True, help="a jepawam-quickstart --output_dir")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--samples", type=int, default=200)
    parser.add_argument("--train_steps", type=int, default=0, help="0: per sample only")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)  # as in a DataLoader worker
    print(f"{describe_cpu()}; torch {torch.__version__}")
    chunk = JepaWamConfig(preset="tiny", device="cpu").chunk_size
    fps = LeRobotDatasetMetadata(REPO_ID, root=args.quickstart / "data").fps
    dataset = LeRobotDataset(REPO_ID, root=args.quickstart / "data", video_backend="pyav",
                             delta_timestamps={ACTION: [i / fps for i in range(chunk)]})
    indices = random.Random(0).sample(range(len(dataset)), args.samples)
    reads = {"released": LEROBOT_QUERY, "column": query_columns}
    per_sample = {name: [] for name in reads}
    decoded = {}
    for _ in range(args.repeats):
        for name, query in reads.items():
            ms, decoded[name] = time_samples(dataset, indices, query)
            per_sample[name].append(ms)
    print(f"{len(dataset.meta.camera_keys)} cameras, action chunk {chunk}, {args.samples} samples x {args.repeats}")
    for name in reads:
        print(f"  {name:9s} {spread(per_sample[name])} ms per sample, {decoded[name]:.0f} images decoded")
    ratio = [c / r for c, r in zip(per_sample["column"], per_sample["released"], strict=True)]
    print(f"  column / released: {spread(ratio)}")
    if args.train_steps:
        steps = {name: [] for name in reads}
        with tempfile.TemporaryDirectory() as workdir:
            for _ in range(args.repeats):
                for name in reads:
                    steps[name].append(train_step_seconds(args.quickstart, args.train_steps, name == "released",
                                                          Path(workdir)))
                    print(f"  lerobot-train, {name}: {steps[name][-1]:.3f} s per step", flush=True)
        ratio = [c / r for c, r in zip(steps["column"], steps["released"], strict=True)]
        print(f"lerobot-train step (batch 32, 2 threads): released {spread(steps['released'])} s, "
              f"column {spread(steps['column'])} s, column / released {spread(ratio)}")


if __name__ == "__main__":
    main()
