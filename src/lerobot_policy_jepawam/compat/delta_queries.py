"""A sample's action chunk read from the action column alone: LeRobot 0.6.1 decodes every camera image of the
chunk's rows to read their actions.

LeRobot sets a custom transform on its HF dataset (`hf_transform_to_torch`), and for such a dataset `datasets` ≥ 4.4
answers both `hf_dataset[key][rows]` and `hf_dataset[rows][key]` by formatting whole rows ("the formatting transform
may require all columns", `datasets.arrow_dataset.Column.__getitem__`). Where cameras are stored as images in the
parquet files, as `jepawam-demos` stores them, each delta query (the `chunk_size` actions of a sample) then decodes
chunk_size × cameras images and throws them away: 16 of a quickstart sample's 18 image decodes. Upstream fixed this
after 0.6.1 (huggingface/lerobot#4314) as here: each key is read through a single-column view (`select_columns`, a
schema projection that keeps the transform, which works column by column), so every value is the same.

LeRobot imports this plugin on every CLI call, and other policies' runs must read their datasets as LeRobot does. So
the column read is installed only when a jepa_wam or pi05_jepa config is made (their `__post_init__`), which LeRobot's
CLIs and `jepawam-cache` do while parsing the command line, before they make the dataset. `lerobot-train` then starts
its DataLoader workers by spawning (its `dataloader_multiprocessing_context`), and a spawned worker makes no config:
so from then on a reader is pickled as a call to `_restore`, which installs the column read in the worker too, and
there turns the reader of a dataset whose policy reads every camera from a feature cache into one that reads no camera
(`data/camera_reads.py`).
"""

import copyreg

import torch
from lerobot.datasets.dataset_reader import DatasetReader

from lerobot_policy_jepawam.data import camera_reads

LEROBOT_QUERY = DatasetReader._query_hf_dataset  # LeRobot's own, which the tests and benchmarks compare against


def query_columns(reader: DatasetReader, query_indices: dict[str, list[int]]) -> dict[str, torch.Tensor]:
    """`DatasetReader._query_hf_dataset`, reading each queried key's rows from that key's column only."""
    views = getattr(reader, "_column_views", None)
    if views is None or views[0] is not reader.hf_dataset:  # the reader loads a new dataset after a download
        views = reader._column_views = (reader.hf_dataset, {})
    result = {}
    for key, rows in query_indices.items():
        if key in reader._meta.video_keys:
            continue
        if reader._absolute_to_relative_idx is not None:
            rows = [reader._absolute_to_relative_idx[i] for i in rows]
        if key not in views[1]:
            views[1][key] = reader.hf_dataset.select_columns([key])
        result[key] = torch.stack(views[1][key][rows][key])
    return result


def _restore(state: dict) -> DatasetReader:
    install()
    reader = DatasetReader.__new__(DatasetReader)
    reader.__dict__.update(state)
    return camera_reads.without_cameras(reader)


def _reduce(reader: DatasetReader):
    return _restore, ({k: v for k, v in reader.__dict__.items() if k != "_column_views"},)


def install() -> None:
    """Read delta queries from their columns in this process and in the DataLoader workers it spawns from now on."""
    DatasetReader._query_hf_dataset = query_columns
    for reader in (DatasetReader, camera_reads.CameraFreeReader):
        copyreg.pickle(reader, _reduce)
