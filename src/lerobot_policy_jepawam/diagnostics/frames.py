"""What the probes read from a LeRobotDataset: its episodes, one camera's frames and the robot state.

A frame is decoded once, and only the probed camera's: images from that parquet column alone, videos through
LeRobot's own decoder, all of an episode's needed timestamps in one call.
"""

import numpy as np
import torch
from lerobot.utils.constants import OBS_STATE
from torch import Tensor

from lerobot_policy_jepawam.diagnostics.sampling import Episode


def episodes_of(meta) -> list[Episode]:
    """Every episode of a dataset's metadata, with its first instruction as its task."""
    table = meta.episodes
    return [Episode(index=int(i), task=str(tasks[0]), start=int(start), length=int(length))
            for i, tasks, start, length in zip(table["episode_index"], table["tasks"], table["dataset_from_index"],
                                               table["length"], strict=True)]


def _column(dataset, key: str) -> np.ndarray:
    return dataset.hf_dataset.select_columns([key]).with_format("numpy")[:][key]


def robot_states(dataset) -> np.ndarray:
    """(frames, S) `observation.state` of every frame, by global index."""
    return np.asarray(_column(dataset, OBS_STATE), dtype=np.float64).reshape(dataset.meta.total_frames, -1)


def frame_tasks(dataset) -> list[str]:
    """The instruction of every frame, by global index."""
    names = {int(i): name for name, i in dataset.meta.tasks["task_index"].items()}
    return [names[int(i)] for i in np.asarray(_column(dataset, "task_index")).reshape(-1)]


class CameraFrames:
    """One camera's frames by global index, as (n, 3, H, W) floats in [0, 1] like LeRobot's loader gives them.
    `dataset` must hold all its episodes, so that a row's position is its global index."""

    def __init__(self, dataset, camera: str):
        if len(dataset.hf_dataset) != dataset.meta.total_frames:
            raise ValueError("read the whole dataset: global frame indices address its rows")
        self.dataset, self.camera = dataset, camera
        self.video = camera in dataset.meta.video_keys
        self.column = None if self.video else dataset.hf_dataset.select_columns([camera])
        self.timestamps = _column(dataset, "timestamp") if self.video else None

    def read(self, episode: Episode, frames: np.ndarray) -> Tensor:
        if not self.video:
            return torch.stack(self.column[frames.tolist()][self.camera])
        from lerobot.datasets.video_utils import decode_video_frames

        meta = self.dataset.meta
        offset = meta.episodes[episode.index][f"videos/{self.camera}/from_timestamp"]
        path = self.dataset.root / meta.get_video_file_path(episode.index, self.camera)
        return decode_video_frames(path, [offset + float(self.timestamps[i]) for i in frames],
                                   self.dataset.tolerance_s)
