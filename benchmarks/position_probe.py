"""How well an object's position can be read off what the policy sees: a probe on V-JEPA tokens or raw pixels.

Fetch's block, from demonstrations with the privileged state:

    jepawam-demos --env.task=push --num_episodes=300 --env.image_size=96 --video=false --env.privileged_state \\
        --seed=1 --root=DIR
    jepawam-cache <the quickstart's --policy.* flags> --dataset.repo_id=local/jepawam_fetch --dataset.root=DIR \\
        --cache_dir=FEATURES          # once per encoder
    PYTHONPATH=src python -m benchmarks.position_probe --root=DIR --features FEATURES [FEATURES ...] --pixels

MetaWorld's goal of one task, from `jepawam-demos --env.type=jepawam_metaworld` (which keeps MetaWorld's raw
observation, hand xyz first and goal xyz last, as `observation.environment_state`):

    PYTHONPATH=src python -m benchmarks.position_probe --root=DIR --target=metaworld_goal \\
        --task="Reach a goal position" --held_out=5 --features FEATURES --pixels

A small learner (a per-token MLP with learnt positions, attention pooling with 4 queries, an MLP head; 3,000
AdamW steps of 64 frames) regresses the object's position and its offset from the effector from each input: the
cache's Z_t tokens of every view, or the views' 8x8-pixel patches (`--pixels`, a dataset of PNG frames). One
episode in `--held_out` is held out; on its frames the probe reports the RMS error in cm, beside the error of
predicting the training mean.
"""

import argparse
import io
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
from lerobot.utils.constants import OBS_ENV_STATE, OBS_STATE
from PIL import Image

from lerobot_policy_jepawam.data.feature_cache import FeatureCache
from lerobot_policy_jepawam.data.statistics import data_files, read_frames
from lerobot_policy_jepawam.sim.tasks import STATE_DIM

TARGETS = {  # name: (the column, the object's entries in it, the effector's entries in it)
    "fetch_block": (OBS_STATE, slice(STATE_DIM, STATE_DIM + 2), slice(0, 2)),  # the privileged state's block xy
    "metaworld_goal": (OBS_ENV_STATE, slice(36, 39), slice(0, 3)),
    "metaworld_object": (OBS_ENV_STATE, slice(4, 7), slice(0, 3)),  # the first object: push's and pick-place's puck
}


class Probe(torch.nn.Module):
    def __init__(self, tokens: int, dim: int, outputs: int, width: int = 96, queries: int = 4):
        super().__init__()
        self.embed = torch.nn.Sequential(torch.nn.Linear(dim, width), torch.nn.GELU(), torch.nn.Linear(width, width))
        self.position = torch.nn.Parameter(torch.randn(tokens, width) * 0.02)
        self.queries = torch.nn.Parameter(torch.randn(queries, width) * 0.02)
        self.pool = torch.nn.MultiheadAttention(width, 4, batch_first=True)
        self.head = torch.nn.Sequential(torch.nn.Linear(queries * width, 128), torch.nn.GELU(),
                                        torch.nn.Linear(128, outputs))

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        h = self.embed(tokens) + self.position
        pooled, _ = self.pool(self.queries.expand(len(h), -1, -1), h, h)
        return self.head(pooled.flatten(1))


def cached_tokens(directory: Path, index: np.ndarray) -> np.ndarray:
    """Z_t of every view, (frames, views * patches, D), of the dataset's frames `index`."""
    return FeatureCache(directory).lookup("current", torch.from_numpy(index), torch.device("cpu")).numpy()


def pixel_patches(root: Path, camera_keys: list[str], rows: np.ndarray, patch: int = 8) -> np.ndarray:
    """The views' `patch` x `patch` pixel patches, (frames, views * patches, 3 * patch**2), of the file-order `rows`."""
    views = []
    for camera in camera_keys:
        column = [row["bytes"] for path in data_files(root)
                  for row in pq.read_table(path, columns=[camera]).column(0).to_pylist()]
        images = np.stack([np.asarray(Image.open(io.BytesIO(column[i])), dtype=np.float32) / 255 for i in rows])
        n, h, w, c = images.shape
        views.append(images.reshape(n, h // patch, patch, w // patch, patch, c).transpose(0, 1, 3, 2, 4, 5)
                     .reshape(n, -1, patch * patch * c))
    return np.concatenate(views, 1)


def probe(tokens: np.ndarray, targets: np.ndarray, test: np.ndarray, steps: int, seed: int) -> tuple[float, float]:
    """RMS errors (cm) on the held-out frames of the position and of the offset, the targets' two halves."""
    torch.manual_seed(seed)
    z, y = torch.tensor(tokens), torch.tensor(targets)
    mean, std = z[~test].mean((0, 1)), z[~test].std((0, 1)) + 1e-6
    z = (z - mean) / std
    y_mean, y_std = y[~test].mean(0), y[~test].std(0) + 1e-6  # + 1e-6: a goal the training episodes share
    net = Probe(z.shape[1], z.shape[2], y.shape[1])
    optimizer = torch.optim.AdamW(net.parameters(), 1e-3, weight_decay=1e-2)
    train, held_out = torch.tensor(np.flatnonzero(~test)), torch.tensor(np.flatnonzero(test))
    for _ in range(steps):
        batch = train[torch.randint(len(train), (64,))]
        loss = ((net(z[batch]) - (y[batch] - y_mean) / y_std) ** 2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        error = ((net(z[held_out]) * y_std + y_mean - y[held_out]) * 100).numpy()
    return rms(error)


def rms(error: np.ndarray) -> tuple[float, float]:
    half = error.shape[1] // 2
    return tuple(float(np.sqrt((e ** 2).sum(1).mean())) for e in (error[:, :half], error[:, half:]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, required=True, help="a jepawam-demos dataset")
    parser.add_argument("--target", choices=TARGETS, default="fetch_block")
    parser.add_argument("--task", help="only the frames of this task (its instruction text)")
    parser.add_argument("--features", type=Path, nargs="*", default=[], help="jepawam-cache directories of it")
    parser.add_argument("--pixels", action="store_true", help="also probe the raw 8x8-pixel patches")
    parser.add_argument("--held_out", type=int, default=10, help="hold out one episode in this many")
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    meta = LeRobotDatasetMetadata("local/probe", root=args.root)
    column, thing, effector = TARGETS[args.target]
    if column not in meta.features or meta.features[column]["shape"][0] < thing.stop:
        raise SystemExit(f"{args.root}: `{column}` holds no {args.target}; record Fetch demos with "
                         "--env.privileged_state, MetaWorld demos with jepawam-demos --env.type=jepawam_metaworld")
    frames = read_frames(args.root, meta.features, [column, "episode_index", "index", "task_index"])
    rows = np.arange(len(frames["index"]))
    if args.task is not None:
        tasks = meta.tasks["task_index"]
        if args.task not in tasks:
            raise SystemExit(f"--task={args.task!r} is not one of the dataset's tasks: {sorted(tasks.index)}")
        rows = np.flatnonzero(frames["task_index"][:, 0] == tasks[args.task])
    position = frames[column][rows]
    targets = np.concatenate([position[:, thing], position[:, thing] - position[:, effector]], 1)
    test = frames["episode_index"][rows, 0] % args.held_out == args.held_out - 1
    baseline = rms((targets[test] - targets[~test].mean(0)) * 100)
    print(f"{args.target}: {len(rows)} frames, {test.sum()} held out; predicting the mean: position "
          f"{baseline[0]:.1f} cm, offset from the effector {baseline[1]:.1f} cm")
    index = frames["index"][rows, 0].astype(np.int64)
    inputs = [(str(d), lambda d=d: cached_tokens(d, index)) for d in args.features]
    inputs += [("8x8-pixel patches", lambda: pixel_patches(args.root, meta.camera_keys, rows))] if args.pixels else []
    for name, load in inputs:
        where, offset = probe(load(), targets, test, args.steps, args.seed)
        print(f"{name}: position {where:.1f} cm, offset from the effector {offset:.1f} cm", flush=True)


if __name__ == "__main__":
    main()
