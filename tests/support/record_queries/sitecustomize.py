"""Records which function answers LeRobot's delta queries, in every Python process started with this directory on
PYTHONPATH (so in lerobot-train's spawned DataLoader workers too): appends "<main|worker> <module>.<function>" to the
file RECORD_QUERIES names, once per process and function."""

import os

import torch.utils.data
from lerobot.datasets.dataset_reader import DatasetReader

get_item = DatasetReader.get_item
recorded = set()


def recording_get_item(self, idx):
    if self.delta_indices is not None:  # get_item calls self._query_hf_dataset
        answer = self._query_hf_dataset.__func__
        line = (f"{'main' if torch.utils.data.get_worker_info() is None else 'worker'} "
                f"{answer.__module__}.{answer.__qualname__}")
        if line not in recorded:
            recorded.add(line)
            with open(os.environ["RECORD_QUERIES"], "a") as record:
                record.write(line + "\n")
    return get_item(self, idx)


DatasetReader.get_item = recording_get_item
