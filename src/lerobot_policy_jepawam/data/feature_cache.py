"""Frozen-feature cache: V-JEPA runs once over a LeRobotDataset instead of on every training step.

Nothing in the encoder trains, yet on the fly it costs V image passes (Z_t) and V two-frame video passes
(the joint target) per sample and epoch. `jepawam-cache` stores both per frame and camera, and training
reads them back by the dataset's global frame `index` when `--policy.feature_cache=DIR` is set:

    DIR/meta.json                 what the features are of (encoder weights hash, resolution, preprocessing,
                                  δ, camera order, dataset) — a mismatch is refused, never used — and each
                                  written shard's size and sha256
    DIR/current/00000.npy ...     Z_t per frame, (frames, V, N, D), fp16 or bf16, memory-mapped
    DIR/target/00000.npy ...      Y_{t,t+δ} per frame, same layout (or the ablated `transition_target` it names)

Shards are written to a temporary name, renamed when complete and then recorded in meta.json, so an
interrupted run resumes by skipping the recorded shards. A reader checks every shard's size when it opens the
cache and a shard's sha256 when it first maps it, so a truncated or altered shard is refused by name. What a policy
caches is its config's `cache_plan()`; cli/cache.py builds a cache, policies/common.py reads it. Image augmentation
(`--dataset.image_transforms.enable=true`) is not reflected in cached features.
"""

import hashlib
import json
import logging
import shutil
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from lerobot_policy_jepawam.data.files import TEMPORARY, write_atomically
from lerobot_policy_jepawam.models.representation import encode_current
from lerobot_policy_jepawam.models.representation import transition_target as encode_target
from lerobot_policy_jepawam.models.vjepa import PREPROCESSING, VJEPAEncoder

logger = logging.getLogger(__name__)

FORMAT_VERSION = 4  # 2: the weights hash rounds to bf16; 3: shard sizes and checksums; 4: the numerics
CONTENTS = ("current", "target")
DTYPES = {"float16": (torch.float16, np.float16), "bfloat16": (torch.bfloat16, np.int16)}  # numpy has no bf16: bits


def encoder_fingerprint(encoder: VJEPAEncoder) -> str:
    """sha256 of the encoder's weights rounded to bf16: names the features, whatever file or seed the weights came
    from, and whether the policy holds them in fp32 or in bf16 (`precision.hold_frozen_weights`)."""
    digest = hashlib.sha256()
    for name, tensor in sorted(encoder.state_dict().items()):
        digest.update(name.encode())
        digest.update(tensor.detach().to("cpu", torch.bfloat16).view(torch.int16).contiguous().numpy().tobytes())
    return digest.hexdigest()


def describe(encoder: VJEPAEncoder, camera_keys: list[str], future_offset: int, contents: tuple[str, ...],
             dataset_meta=None, *, transition_target: str = "joint") -> dict:
    """The fields a cache must agree on with the training run that reads it (the dataset's, when known)."""
    spec = encoder.spec
    description = {
        "format": FORMAT_VERSION,
        "encoder_sha256": encoder_fingerprint(encoder),
        "encoder": {"embed_dim": spec.embed_dim, "depth": spec.depth, "patch_size": spec.patch_size,
                    # `vjepa_numerics`: the weights hash cannot tell them apart, as it rounds to bf16
                    "numerics": str(encoder.dtype).removeprefix("torch.")},
        "resolution": spec.img_size,
        "preprocessing": PREPROCESSING,
        "future_offset": future_offset,
        "camera_keys": list(camera_keys),
        "contents": list(contents),
    }
    if "target" in contents:
        description["transition_target"] = transition_target
    if dataset_meta is not None:
        description["dataset"] = {"repo_id": dataset_meta.repo_id, "total_frames": dataset_meta.total_frames,
                                  "fps": dataset_meta.fps}
    return description


@dataclass
class CachePlan:
    """What one policy caches (`cache_plan()` of its config): the frozen encoder it trains with, its cameras in order,
    which features, and δ."""

    encoder: VJEPAEncoder
    camera_keys: list[str]
    contents: tuple[str, ...]
    future_offset: int
    transition_target: str = "joint"

    def delta_timestamps(self, dataset_meta) -> dict[str, list[float]]:
        """Frames t and t+δ of every observation key, as training without a cache loads them."""
        return {key: [0, self.future_offset / dataset_meta.fps] for key in dataset_meta.features
                if key.startswith("observation.")}

    def describe(self, dataset_meta=None) -> dict:
        return describe(self.encoder, self.camera_keys, self.future_offset, self.contents, dataset_meta,
                        transition_target=self.transition_target)


class FeatureCache:
    """Read side: memory-mapped shards, looked up by global frame index."""

    def __init__(self, directory: str | Path):
        self.directory = Path(directory)
        meta_file = self.directory / "meta.json"
        if not meta_file.is_file():
            raise FileNotFoundError(f"no feature cache at {self.directory} (missing meta.json): build it with "
                                    "`jepawam-cache`, or unset `--policy.feature_cache` to encode on the fly")
        self.meta = json.loads(meta_file.read_text())
        self.shard_size = self.meta["shard_size"]
        total = self.meta["dataset"]["total_frames"]
        self.num_shards = -(-total // self.shard_size)
        self.records: dict[str, dict] = self.meta.get("shards", {})
        self._shards: dict[tuple[str, int], np.ndarray] = {}

    def check(self, expected: dict) -> None:
        """Refuse a cache made with other settings, naming every field that differs."""
        diffs = _differences(self.meta, expected)
        if diffs:
            raise ValueError(f"feature cache {self.directory} does not match this run ({diffs}). Rebuild it with "
                             "`jepawam-cache` for this policy and dataset, or unset `--policy.feature_cache`.")
        names = [_shard_name(c, i) for i in range(self.num_shards) for c in self.meta["contents"]]
        absent = [name for name in names if name not in self.records or not (self.directory / name).is_file()]
        if absent:
            raise ValueError(f"feature cache {self.directory} is incomplete ({len(absent)} shards missing, e.g. "
                             f"{absent[0]}): run the same `jepawam-cache` command again to finish it")
        for name in names:
            size = (self.directory / name).stat().st_size
            if size != self.records[name]["bytes"]:
                raise ValueError(f"feature cache shard {self.directory / name} has {size} bytes, "
                                 f"{self.records[name]['bytes']} were written: delete it and run the same "
                                 "`jepawam-cache` command again")

    def _shard(self, content: str, shard: int) -> np.ndarray:
        if (content, shard) not in self._shards:
            name = _shard_name(content, shard)
            path, record = self.directory / name, self.records[name]
            if _sha256(path) != record["sha256"]:  # once per shard and run: one sequential read of it
                raise ValueError(f"feature cache shard {path} is not the file that was written (sha256 differs): "
                                 "delete it and run the same `jepawam-cache` command again")
            self._shards[content, shard] = np.load(path, mmap_mode="r")
        return self._shards[content, shard]

    def lookup(self, content: str, index: Tensor, device: torch.device) -> Tensor:
        """(B,) global frame indices -> (B, V * N, D) float32 features on `device`."""
        torch_dtype, _ = DTYPES[self.meta["dtype"]]
        rows = [self._shard(content, int(i) // self.shard_size)[int(i) % self.shard_size] for i in index.tolist()]
        features = torch.from_numpy(np.stack(rows)).view(torch_dtype)
        return features.flatten(1, 2).to(device=device, dtype=torch.float32)


def _differences(have: dict, want: dict) -> str:
    """'' when `have` satisfies `want`; `contents` only needs to include the wanted ones."""
    diffs = [f"{k}: cache has {have.get(k)!r}, needed {v!r}" for k, v in want.items()
             if (not set(v) <= set(have.get(k, ())) if k == "contents" else have.get(k) != v)]
    return "; ".join(diffs)


def _shard_name(content: str, shard: int) -> str:
    return f"{content}/{shard:05d}.npy"


def _sha256(path: Path) -> str:
    with path.open("rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def _write_meta(meta_file: Path, meta: dict) -> None:
    write_atomically(meta_file, lambda tmp: tmp.write_text(json.dumps(meta, indent=2)))


def _start(directory: Path, meta: dict) -> dict[str, dict]:
    """Create or reopen the cache at `directory` for `meta` -> the shards already written. A cache made with other
    settings is refused; a shard being written when a run was killed is deleted."""
    meta_file = directory / "meta.json"
    records = {}
    if meta_file.is_file():
        existing = json.loads(meta_file.read_text())
        diffs = _differences(existing, meta)
        if diffs:
            raise ValueError(f"{directory} holds a cache made with other settings ({diffs}): pass another "
                             "--cache_dir or delete it")
        records = existing.get("shards", {})
    directory.mkdir(parents=True, exist_ok=True)
    for content in meta["contents"]:
        (directory / content).mkdir(exist_ok=True)
    for stale in directory.glob(f"*/*{TEMPORARY}.npy"):
        stale.unlink()
    _write_meta(meta_file, meta | {"shards": records})
    return records


def _check_space(directory: Path, description: dict, encoder: VJEPAEncoder) -> None:
    total = description["dataset"]["total_frames"]
    tokens = len(description["camera_keys"]) * encoder.spec.num_patches * encoder.embed_dim
    bytes_needed = total * tokens * 2 * len(description["contents"])
    free = shutil.disk_usage(directory).free
    if bytes_needed > free:
        raise OSError(f"the cache needs {bytes_needed / 2**30:.1f} GiB and {directory} has {free / 2**30:.1f} GiB "
                      "free: choose another --cache_dir")
    logger.info("Feature cache: %d frames, %.2f MiB per frame, %.1f GiB in all", total,
                bytes_needed / total / 2**20, bytes_needed / 2**30)


def _encode_shard(encoder: VJEPAEncoder, description: dict, batches, lo: int, hi: int, dtype: str, device: str,
                  bar) -> dict[str, np.ndarray]:
    """Every content of frames lo..hi-1 from `batches`, as the shard's arrays."""
    torch_dtype, np_dtype = DTYPES[dtype]
    # A bf16 policy's own encoder holds its weights in bf16 (`hold_frozen_weights`): run it as training does.
    held = any(p.dtype == torch.bfloat16 for p in encoder.parameters())
    autocast = torch.autocast(torch.device(device).type, dtype=torch.bfloat16, enabled=held)
    views, patches = len(description["camera_keys"]), encoder.spec.num_patches
    out = {c: np.empty((hi - lo, views, patches, encoder.embed_dim), dtype=np_dtype) for c in description["contents"]}
    for index, current, future in batches:
        rows = (index - lo).numpy()
        current = current.to(device)
        features = {}
        with autocast:
            if "current" in out:
                features["current"] = encode_current(encoder, current)
            if "target" in out:
                features["target"] = encode_target(encoder, description["transition_target"], current,
                                                   future.to(device), features.get("current"))
        for content, value in features.items():
            value = value.reshape(len(rows), views, patches, -1).to("cpu", torch_dtype)
            out[content][rows] = value.view(torch.int16).numpy() if dtype == "bfloat16" else value.numpy()
        bar.update(len(rows))
    return out


@torch.no_grad()
def build(directory: str | Path, description: dict, encoder: VJEPAEncoder, frames, *, shard_size: int = 1024,
          dtype: str = "float16", device: str = "cpu", show_progress: bool = True) -> Path:
    """Encode every frame of `frames` and write the shards that are not there yet.

    `frames(lo, hi)` yields batches `(index, current, future)` for global frames lo..hi-1 with current and
    future as (B, V, 3, H, W) in [0, 1] (future is None when only Z_t is cached)."""
    from tqdm import tqdm

    directory = Path(directory)
    meta = {**description, "shard_size": shard_size, "dtype": dtype}
    records = _start(directory, meta)
    meta["shards"] = records
    _check_space(directory, description, encoder)

    encoder = encoder.to(device).eval()
    total = description["dataset"]["total_frames"]
    ranges = [(lo, min(lo + shard_size, total)) for lo in range(0, total, shard_size)]
    todo = [(i, r) for i, r in enumerate(ranges)
            if not all(_shard_name(c, i) in records for c in description["contents"])]
    done = total - sum(hi - lo for _, (lo, hi) in todo)
    with tqdm(total=total, initial=done, unit="frame", disable=not show_progress, desc="V-JEPA features") as bar:
        for shard, (lo, hi) in todo:
            for content, array in _encode_shard(encoder, description, frames(lo, hi), lo, hi, dtype, device,
                                                bar).items():
                name = _shard_name(content, shard)
                write_atomically(directory / name, partial(np.save, arr=array))
                records[name] = {"bytes": (directory / name).stat().st_size, "sha256": _sha256(directory / name)}
            _write_meta(directory / "meta.json", meta)
    return directory
