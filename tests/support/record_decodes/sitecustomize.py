"""Records every camera frame LeRobot's dataset reader decodes, in every Python process started with this directory on
PYTHONPATH (so in lerobot-train's spawned DataLoader workers too): appends "<main|worker> <image|video> <pid>" to the
file RECORD_DECODES names, a line per image decoded from the parquet files or per video query."""

import os

import torch.utils.data
from datasets.features import Image
from lerobot.datasets import dataset_reader

decode_image, decode_video = Image.decode_example, dataset_reader.decode_video_frames


def record(kind: str) -> None:
    process = "main" if torch.utils.data.get_worker_info() is None else "worker"
    with open(os.environ["RECORD_DECODES"], "a") as out:
        out.write(f"{process} {kind} {os.getpid()}\n")


def recording_image(self, *args, **kwargs):
    record("image")
    return decode_image(self, *args, **kwargs)


def recording_video(*args, **kwargs):
    record("video")
    return decode_video(*args, **kwargs)


Image.decode_example = recording_image
dataset_reader.decode_video_frames = recording_video
