"""Global normalisation statistics of a LeRobotDataset's state and action, and the check that inputs fit them.

LeRobot 0.6.1 stores `q01`…`q99` as the frame-count-weighted mean of per-episode quantiles
(`compute_stats.aggregate_feature_stats`, huggingface/lerobot#4156): narrower than the data's own 1st/99th
percentiles, and `q01 ≈ q99` (~1e-10 apart) for a dimension that is constant within each episode (a goal
position), which then normalises to ~1e7 and beyond. Both policies normalise state and action by q01/q99, so they
get the quantiles of all of the dataset's frames instead, as the authors compute them (`np.quantile`).

The pass is exact: only the numeric columns are read from the dataset's parquet files, never an image (1M
frames x 32 dims: 128 MB as float32, about 4x that while the quantiles are taken). Its result is cached under
the dataset's fingerprint: the data files' paths, sizes and mtimes and the features' names, dtypes and shapes.
A v3 dataset rewrites or adds a parquet file whenever its frames change, so that changes the fingerprint;
hashing the files' contents would cost as much as the pass it saves.

`jepawam-stats` (cli/stats.py) rewrites a dataset's meta/stats.json with them.
"""

import hashlib
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from lerobot.datasets.io_utils import write_stats
from lerobot.datasets.utils import serialize_dict
from lerobot.utils.constants import ACTION, OBS_PREFIX

from lerobot_policy_jepawam.data.files import write_atomically

logger = logging.getLogger(__name__)

QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}  # LeRobot's keys and levels
RANGE_LIMIT = 1.5  # normalised values beyond it mean the statistics do not describe the data
RANGE_TOLERANCE = 0.05  # share of frames allowed beyond RANGE_LIMIT before the check warns
_VERSION = 1  # bump when what is computed changes, so old cache entries are not reused


def default_cache_dir() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "lerobot_policy_jepawam" / "stats"


def numeric_keys(features: dict[str, dict]) -> list[str]:
    """The action and the non-visual observations: what the state/action normalisers read."""
    return sorted(k for k, ft in features.items() if (k == ACTION or k.startswith(OBS_PREFIX))
                  and ft["dtype"] not in ("image", "video", "string"))


def data_files(root: Path) -> list[Path]:
    return sorted((Path(root) / "data").rglob("*.parquet"))


def fingerprint(root: Path, features: dict[str, dict]) -> str:
    files = [(str(p.relative_to(root)), p.stat().st_size, p.stat().st_mtime_ns) for p in data_files(root)]
    specs = [(k, features[k]["dtype"], list(features[k]["shape"])) for k in numeric_keys(features)]
    return hashlib.sha256(json.dumps([_VERSION, specs, files]).encode()).hexdigest()[:32]


def read_frames(root: Path, features: dict[str, dict], keys: list[str] | None = None) -> dict[str, np.ndarray]:
    """{key: (frames, D) float32} of every frame in the dataset's data files, in file order."""
    root = Path(root)
    files = data_files(root)
    if not files:
        raise FileNotFoundError(f"no data/*.parquet under {root}: global statistics need a LeRobotDataset v3's "
                                "data files (download it, or pass its local `--dataset.root`)")
    keys = numeric_keys(features) if keys is None else keys
    columns: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    for path in files:
        table = pq.read_table(path, columns=keys)
        for key in keys:
            column = table.column(key).combine_chunks()
            values = column.flatten() if hasattr(column, "flatten") else column
            columns[key].append(values.to_numpy(zero_copy_only=False).astype(np.float32).reshape(len(column), -1))
    return {k: np.concatenate(v) for k, v in columns.items()}


def compute_statistics(frames: dict[str, np.ndarray]) -> dict[str, dict[str, np.ndarray]]:
    """LeRobot's stats keys, each over all frames: min/max/mean/std/count and the quantiles of `QUANTILES`."""
    stats = {}
    for key, x in frames.items():
        x64 = x.astype(np.float64)
        q = np.quantile(x64, list(QUANTILES.values()), axis=0)
        stats[key] = {"min": x64.min(0), "max": x64.max(0), "mean": x64.mean(0), "std": x64.std(0),
                      "count": np.array([len(x)]), **dict(zip(QUANTILES, q, strict=True))}
    return stats


def normalise(x: np.ndarray, stats: dict[str, np.ndarray]) -> np.ndarray:
    """LeRobot's QUANTILES normalisation, its 1e-8 denominator for `q01 == q99` included."""
    denom = np.asarray(stats["q99"]) - np.asarray(stats["q01"])
    return 2.0 * (x - np.asarray(stats["q01"])) / np.where(denom == 0, 1e-8, denom) - 1.0


def beyond_range(x: np.ndarray, stats: dict[str, np.ndarray], limit: float = RANGE_LIMIT) -> float:
    """Share of frames that normalise some dimension beyond ±`limit`."""
    return float((np.abs(normalise(x, stats)) > limit).any(axis=1).mean())


@dataclass
class GlobalStatistics:
    stats: dict[str, dict[str, np.ndarray]]
    beyond_range: dict[str, float]  # share of frames beyond ±RANGE_LIMIT under `stats`, per feature
    cached: bool


def global_statistics(root: Path, features: dict[str, dict], cache_dir: Path | None = None) -> GlobalStatistics:
    root = Path(root)
    cache = (cache_dir or default_cache_dir()) / f"{fingerprint(root, features)}.json"
    if cache.is_file():
        payload = json.loads(cache.read_text())
        stats = {k: {s: np.asarray(v) for s, v in ft.items()} for k, ft in payload["stats"].items()}
        return GlobalStatistics(stats, payload["beyond_range"], cached=True)
    frames = read_frames(root, features)
    stats = compute_statistics(frames)
    beyond = {k: beyond_range(x, stats[k]) for k, x in frames.items()}
    cache.parent.mkdir(parents=True, exist_ok=True)
    payload = {"root": str(root), "stats": serialize_dict(stats), "beyond_range": beyond}
    write_atomically(cache, lambda tmp: tmp.write_text(json.dumps(payload)))  # ranks of one run may race
    return GlobalStatistics(stats, beyond, cached=False)


def warn_if_out_of_range(beyond: dict[str, float], what: str) -> list[str]:
    """Log a warning per feature whose normalised frames leave ±RANGE_LIMIT too often; return those features."""
    bad = [k for k, share in beyond.items() if share > RANGE_TOLERANCE]
    for key in bad:
        logger.warning(f"{beyond[key]:.0%} of frames normalise some `{key}` dimension beyond ±{RANGE_LIMIT} under "
                       f"{what} (more than {RANGE_TOLERANCE:.0%}): the statistics do not describe the data")
    return bad


def use_global_statistics(dataset_meta, cache_dir: Path | None = None) -> None:
    """Replace `dataset_meta.stats`' state and action entries in place by global ones.

    lerobot-train hands the policy `dataset.meta` before it builds the processors from `dataset.meta.stats`
    (or overrides a pretrained path's normaliser stats with them), so correcting them here reaches every
    path that saves stats into a checkpoint. A resume keeps the checkpoint's stats, as LeRobot does."""
    try:
        result = global_statistics(dataset_meta.root, dataset_meta.features, cache_dir)
    except FileNotFoundError as err:
        logger.warning(f"keeping the dataset's stored normalisation statistics: {err}")
        return
    if dataset_meta.stats is None:
        dataset_meta.stats = {}
    for key, stats in result.stats.items():
        dataset_meta.stats[key] = dict(dataset_meta.stats.get(key, {})) | stats
    frames = int(next(iter(result.stats.values()))["count"][0])
    logger.info(f"normalisation statistics of {', '.join(result.stats)}: quantiles over all {frames} frames "
                f"({'cached' if result.cached else 'computed'}), in place of LeRobot's per-episode averages")
    warn_if_out_of_range(result.beyond_range, "the dataset's global statistics")


def pipeline_statistics(dataset_stats: dict | None, dataset_meta=None) -> dict | None:
    """What a processor factory normalises with: `dataset_meta`'s statistics made global, where a caller gives it
    (lerobot-train does not: the policy corrects `dataset.meta.stats` in place before the processors are built)."""
    if dataset_meta is None:
        return dataset_stats
    use_global_statistics(dataset_meta)
    return dataset_meta.stats


def lerobot_statistics(root: Path, keys: list[str]) -> dict[str, dict[str, np.ndarray]]:
    """What LeRobot 0.6.1 stores in meta/stats.json: its aggregate of the per-episode stats in meta/episodes."""
    from lerobot.datasets.compute_stats import aggregate_stats

    names = ("min", "max", "mean", "std", "count", *QUANTILES)
    episodes = []
    for path in sorted((Path(root) / "meta" / "episodes").rglob("*.parquet")):
        rows = pq.read_table(path, columns=[f"stats/{k}/{n}" for k in keys for n in names]).to_pylist()
        episodes += [{k: {n: np.asarray(row[f"stats/{k}/{n}"]) for n in names} for k in keys} for row in rows]
    return aggregate_stats(episodes)


def write_statistics(root: Path, features: dict[str, dict] | None = None, cache_dir: Path | None = None) -> dict:
    """Rewrite `root/meta/stats.json` with global statistics for state and action (other entries kept)."""
    from lerobot.datasets.io_utils import load_info, load_stats

    root = Path(root)
    features = features or load_info(root).features
    stats = load_stats(root) or {}
    stats.update(global_statistics(root, features, cache_dir).stats)
    write_stats(stats, root)
    return stats

