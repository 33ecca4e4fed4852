"""LeRobot imports the plugin on every CLI call, yet other policies' runs stay as LeRobot made them: they read their
datasets with LeRobot's own query and pickle its readers as LeRobot does. Only a jepa_wam or pi05_jepa config
installs the column read (`compat/delta_queries.py`)."""

import json
import os
import subprocess
import sys
from pathlib import Path
from unittest import mock

import pytest
from helpers import CAMERAS, tiny_overrides, write_dataset

from lerobot_policy_jepawam.compat import delta_queries
from lerobot_policy_jepawam.policies.jepa_wam.configuration_jepawam import JepaWamConfig
from lerobot_policy_jepawam.policies.pi05_jepa.configuration_pi05jepa import PI05JepaConfig

BIN = Path(sys.executable).parent
RECORDER = Path(__file__).parent / "support" / "record_queries"  # its sitecustomize records who answers a query
LEROBOT = "lerobot.datasets.dataset_reader.DatasetReader._query_hf_dataset"
COLUMN = "lerobot_policy_jepawam.compat.delta_queries.query_columns"
# ACT from scratch (no ImageNet download) and small enough for a CPU.
ACT_FLAGS = ["--policy.pretrained_backbone_weights=null", "--policy.chunk_size=4", "--policy.n_action_steps=4",
             "--policy.dim_model=32", "--policy.n_heads=2", "--policy.dim_feedforward=64",
             "--policy.n_encoder_layers=1", "--policy.n_decoder_layers=1", "--policy.use_vae=false"]


def test_a_process_with_the_plugin_keeps_lerobots_reader_until_one_of_its_configs_is_made():
    code = """
import copyreg
from lerobot.configs.policies import PreTrainedConfig
from lerobot.datasets.dataset_reader import DatasetReader
from lerobot.utils.import_utils import register_third_party_plugins
register_third_party_plugins()
for policy in ("act", "jepa_wam"):
    PreTrainedConfig.get_choice_class(policy)(device="cpu")
    query = DatasetReader._query_hf_dataset
    print(policy, f"{query.__module__}.{query.__qualname__}", DatasetReader in copyreg.dispatch_table)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.splitlines() == [f"act {LEROBOT} False", f"jepa_wam {COLUMN} True"]


@pytest.mark.parametrize("config", [JepaWamConfig, PI05JepaConfig])
def test_each_of_its_policy_configs_installs_the_column_read(config):
    with mock.patch.object(delta_queries, "install") as install:
        config(device="cpu")
    install.assert_called_once_with()


@pytest.mark.slow
@pytest.mark.parametrize(("policy", "workers", "answers"), [
    ("act", 0, {f"main {LEROBOT}"}),
    ("act", 1, {f"worker {LEROBOT}"}),  # lerobot-train spawns the worker: it imports the plugin afresh
    ("jepa_wam", 1, {f"worker {COLUMN}"}),
])
def test_lerobot_train_reads_as_lerobot_does_unless_the_policy_is_ours(tmp_path, backbones, policy, workers,
                                                                        answers):
    data = write_dataset(tmp_path / "data")
    flags = ACT_FLAGS if policy == "act" else [*(f"--policy.{k}={v}" for k, v in tiny_overrides(backbones).items()),
                                               f"--policy.camera_keys={json.dumps(CAMERAS)}"]
    record = tmp_path / "queries.txt"
    env = os.environ | {"PYTHONPATH": os.pathsep.join(filter(None, [str(RECORDER), os.environ.get("PYTHONPATH")])),
                        "RECORD_QUERIES": str(record), "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
    run = subprocess.run([str(BIN / "lerobot-train"), f"--policy.type={policy}", *flags, "--policy.device=cpu",
                          "--policy.push_to_hub=false", "--dataset.repo_id=local/jepawam_toy", f"--dataset.root={data}",
                          "--batch_size=2", f"--num_workers={workers}", "--steps=2", "--save_checkpoint=false",
                          "--wandb.enable=false", f"--output_dir={tmp_path / 'train'}"],
                         env=env, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-6000:]
    assert set(record.read_text().splitlines()) == answers
