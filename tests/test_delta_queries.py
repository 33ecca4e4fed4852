"""A sample's action chunk is read from the action column alone, with the values of LeRobot 0.6.1's own query."""

import subprocess
import sys
from multiprocessing.reduction import ForkingPickler
from unittest import mock

import pytest
import torch
from datasets.features import Image
from helpers import CAMERAS, write_dataset
from lerobot.datasets.dataset_reader import DatasetReader
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import ACTION

from lerobot_policy_jepawam.compat import delta_queries
from lerobot_policy_jepawam.policies.jepa_wam.configuration_jepawam import JepaWamConfig

CHUNK = 4


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("delta") / "data", episodes=3, length=6)


def samples(root, episodes=None) -> tuple[list[dict], int]:
    """Every sample of the dataset (chunks running past an episode's end included) and the images decoded."""
    dataset = LeRobotDataset("local/jepawam_toy", root=root, episodes=episodes,
                             delta_timestamps={ACTION: [i / 10 for i in range(CHUNK)]})
    with mock.patch.object(Image, "decode_example", autospec=True, side_effect=Image.decode_example) as decode:
        items = [dataset[i] for i in range(len(dataset))]
    return items, decode.call_count


@pytest.mark.parametrize("episodes", [None, [1, 2]])  # [1, 2]: absolute frame indices differ from the rows'
def test_chunk_read_from_its_column_gives_lerobots_values(root, episodes):
    with mock.patch.object(DatasetReader, "_query_hf_dataset", delta_queries.query_columns):
        ours, decoded = samples(root, episodes)
    with mock.patch.object(DatasetReader, "_query_hf_dataset", delta_queries.LEROBOT_QUERY):
        theirs, decoded_by_lerobot = samples(root, episodes)
    assert len(ours) == len(theirs) == 6 * (3 if episodes is None else 2)
    for a, b in zip(ours, theirs, strict=True):
        assert a.keys() == b.keys()
        for key, value in a.items():
            assert torch.equal(value, b[key]) if isinstance(value, torch.Tensor) else value == b[key], key
    assert any(a[f"{ACTION}_is_pad"].any() for a in ours)  # chunks padded at an episode's end were compared too
    assert decoded == len(ours) * len(CAMERAS)  # the sample's own frame only
    assert decoded_by_lerobot == len(ours) * len(CAMERAS) * (1 + CHUNK)


def test_a_spawned_worker_reads_from_the_column_too(root, tmp_path):
    # lerobot-train spawns its DataLoader workers, and a spawned worker makes no config: the pickled dataset must
    # bring the column read with it.
    JepaWamConfig(device="cpu")
    dataset = LeRobotDataset("local/jepawam_toy", root=root, delta_timestamps={ACTION: [i / 10 for i in range(CHUNK)]})
    dataset[0]  # the main process's column views stay behind
    (tmp_path / "dataset.pkl").write_bytes(bytes(ForkingPickler.dumps(dataset)))
    worker = f"""
import pickle, sys
from lerobot.datasets.dataset_reader import DatasetReader
assert "lerobot_policy_jepawam" not in sys.modules
dataset = pickle.loads(open({str(tmp_path / "dataset.pkl")!r}, "rb").read())
assert not hasattr(dataset.reader, "_column_views")
print(DatasetReader._query_hf_dataset.__module__, dataset[3]["{ACTION}"].tolist())
"""
    out = subprocess.run([sys.executable, "-c", worker], capture_output=True, text=True,
                         check=True).stdout.split(" ", 1)
    assert out[0] == "lerobot_policy_jepawam.compat.delta_queries"
    assert out[1].strip() == str(dataset[3][ACTION].tolist())
