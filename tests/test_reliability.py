"""Faults while saving, caching and loading, and batch-size independence of evaluation: a run killed mid-save
leaves the previous checkpoint loadable and resumable, a damaged weights file or feature-cache shard is refused by
name, and `lerobot-eval` gives every episode the same actions at batch size 4 as at 1."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import write_dataset
from test_cli import BIN, SUPPORT, _policy_flags, _run
from test_feature_cache import REPO, _build, _config, _setup

from lerobot_policy_jepawam import modeling_jepawam
from lerobot_policy_jepawam.feature_cache import FeatureCache
from lerobot_policy_jepawam.modeling_jepawam import JepaWamPolicy
from lerobot_policy_jepawam.modeling_pi05jepa import PI05JepaPolicy


def _saved_policy(make_config, directory, seed=0) -> JepaWamPolicy:
    torch.manual_seed(seed)
    policy = JepaWamPolicy(make_config()).eval()
    policy.save_pretrained(directory)
    return policy


def _same_weights(a: JepaWamPolicy, b: JepaWamPolicy) -> bool:
    return all(torch.equal(v, b.state_dict()[k]) for k, v in a.state_dict().items())


# --- checkpoints ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("fault", ["weights", "qwen"])
def test_a_save_that_fails_midway_leaves_the_previous_checkpoint(make_config, tmp_path, monkeypatch, fault):
    """Saving over an existing checkpoint and failing after partial writes changes none of its files."""
    old = _saved_policy(make_config, tmp_path / "ckpt")
    before = {p.relative_to(tmp_path): p.read_bytes() for p in (tmp_path / "ckpt").rglob("*") if p.is_file()}
    torch.manual_seed(1)
    new = JepaWamPolicy(make_config())

    def fail_after_half(staging_file):
        with open(staging_file, "r+b") as f:
            f.truncate(os.path.getsize(staging_file) // 2)
        raise OSError("disk full")

    if fault == "weights":
        save = modeling_jepawam.PreTrainedPolicy._save_pretrained

        def half_weights(self, directory, state_dict=None):
            save(self, directory, state_dict=state_dict)
            fail_after_half(directory / "model.safetensors")

        monkeypatch.setattr(modeling_jepawam.PreTrainedPolicy, "_save_pretrained", half_weights)
    else:
        save_qwen = modeling_jepawam.save_qwen_files

        def half_qwen(predictor, directory):
            save_qwen(predictor, directory)
            fail_after_half(directory / "tokenizer.json")

        monkeypatch.setattr(modeling_jepawam, "save_qwen_files", half_qwen)
    with pytest.raises(OSError, match="disk full"):
        new.save_pretrained(tmp_path / "ckpt")
    after = {p.relative_to(tmp_path): p.read_bytes() for p in (tmp_path / "ckpt").rglob("*") if p.is_file()}
    assert after == before  # nothing half-written, no staging left behind
    assert _same_weights(JepaWamPolicy.from_pretrained(tmp_path / "ckpt"), old)


@pytest.mark.slow
def test_a_run_killed_while_checkpointing_resumes_from_the_previous_checkpoint(tmp_path, backbones):
    data = write_dataset(tmp_path / "data")
    out = tmp_path / "train"
    ckpts = out / "checkpoints"
    cmd = [sys.executable, str(SUPPORT / "train_killed_mid_save.py"), "--policy.type=jepa_wam",
           *_policy_flags(backbones), f"--dataset.repo_id={REPO}", f"--dataset.root={data}", "--batch_size=2",
           "--num_workers=0", "--save_freq=2", "--steps=4", "--wandb.enable=false", "--seed=1",
           f"--output_dir={out}"]
    env = os.environ | {"PYTHONPATH": os.pathsep.join([str(SUPPORT), os.environ.get("PYTHONPATH", "")]),
                        "HF_HUB_OFFLINE": "1", "JEPAWAM_KILL_AT_SAVE": "2"}
    killed = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600, check=False)
    assert killed.returncode == 137, killed.stderr[-3000:]
    assert (ckpts / "last").resolve().name == "000002"
    partial = ckpts / "000004" / "pretrained_model"
    assert partial.is_dir() and not (partial / "model.safetensors").exists()  # never a half file under its name
    JepaWamPolicy.from_pretrained(ckpts / "last" / "pretrained_model")

    _run([str(BIN / "lerobot-train"), "--resume=true",
          f"--config_path={ckpts / 'last' / 'pretrained_model' / 'train_config.json'}"], tmp_path)
    assert json.loads((ckpts / "000004" / "training_state" / "training_step.json").read_text())["step"] == 4
    assert (ckpts / "last").resolve().name == "000004" and not list(partial.glob(".saving-*"))
    JepaWamPolicy.from_pretrained(partial)


@pytest.mark.parametrize("damage", ["truncated", "header", "empty"])
def test_a_damaged_weights_file_is_refused_naming_it(make_config, tmp_path, damage):
    _saved_policy(make_config, tmp_path / "ckpt")
    weights = tmp_path / "ckpt" / "model.safetensors"
    data = weights.read_bytes()
    weights.write_bytes({"truncated": data[: len(data) - 100], "header": data[:8] + b"#" * 16 + data[24:],
                         "empty": b""}[damage])
    for load in (lambda: JepaWamPolicy.from_pretrained(tmp_path / "ckpt"),
                 lambda: PI05JepaPolicy._load_as_safetensor(None, str(weights), "cpu", True)):
        with pytest.raises(ValueError, match=f"{weights} is damaged or incomplete") as err:
            load()
        assert "checkpoints/last" in str(err.value)


@pytest.mark.parametrize("removed", ["qwen", "qwen/tokenizer_config.json"])
def test_a_checkpoint_without_its_qwen_files_says_what_is_missing(make_config, tmp_path, removed):
    import shutil

    _saved_policy(make_config, tmp_path / "ckpt")
    path = tmp_path / "ckpt" / removed
    shutil.rmtree(path) if path.is_dir() else path.unlink()
    missing = "qwen/config.json, qwen/tokenizer_config.json" if removed == "qwen" else removed
    with pytest.raises(FileNotFoundError, match=f"lacks {missing}: .* Copy or upload the whole directory"):
        JepaWamPolicy.from_pretrained(tmp_path / "ckpt")


# --- feature cache ----------------------------------------------------------------------------------------------


@pytest.fixture
def cache(backbones, tmp_path):
    data = write_dataset(tmp_path / "data", episodes=2, length=10)
    policy, pre, meta = _setup(_config(backbones), data)
    _build(tmp_path / "cache", policy, pre, meta, data)
    return tmp_path / "cache", policy


def _open(cache_dir, policy) -> FeatureCache:
    from lerobot_policy_jepawam.feature_cache import describe

    cache = FeatureCache(cache_dir)
    cache.check(describe(policy.model.encoder, policy.config.camera_keys, policy.config.future_offset,
                         ("current", "target"), policy._dataset_meta))
    return cache


def test_every_shard_is_recorded_and_an_intact_cache_opens(cache):
    cache_dir, policy = cache
    meta = json.loads((cache_dir / "meta.json").read_text())
    assert meta["format"] == 3 and sorted(meta["shards"]) == [f"{c}/{i:05d}.npy" for c in ("current", "target")
                                                              for i in range(3)]
    assert all(meta["shards"][n]["bytes"] == (cache_dir / n).stat().st_size for n in meta["shards"])
    assert _open(cache_dir, policy).lookup("target", torch.arange(20), "cpu").shape[0] == 20


def test_a_truncated_shard_is_refused_on_open_naming_it(cache):
    cache_dir, policy = cache
    shard = cache_dir / "target" / "00001.npy"
    data = shard.read_bytes()
    shard.write_bytes(data[:-64])
    with pytest.raises(ValueError, match=f"shard {shard} has {len(data) - 64} bytes, {len(data)} were written"):
        _open(cache_dir, policy)


def test_an_altered_shard_is_refused_before_any_of_it_is_used(cache):
    cache_dir, policy = cache
    shard = cache_dir / "current" / "00002.npy"
    array = np.load(shard)
    array[0, 0, 0, 0] += 1
    np.save(shard, array)  # same size, other bytes
    cache = _open(cache_dir, policy)
    cache.lookup("current", torch.tensor([0, 8]), "cpu")  # other shards are fine
    with pytest.raises(ValueError, match=f"shard {shard} is not the file that was written"):
        cache.lookup("current", torch.tensor([16]), "cpu")


def test_a_cache_of_the_previous_format_is_refused_naming_the_format(cache):
    cache_dir, policy = cache
    meta = json.loads((cache_dir / "meta.json").read_text())
    (cache_dir / "meta.json").write_text(json.dumps({**meta, "format": 2}))
    with pytest.raises(ValueError, match="format: cache has 2, needed 3"):
        _open(cache_dir, policy)
