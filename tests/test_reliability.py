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
from helpers import (
    BIN,
    SUPPORT,
    TOY_REPO,
    _policy_flags,
    _run,
    build_cache,
    dataset_config,
    dataset_policy,
    make_batch,
    observation,
    write_dataset,
)
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.utils.constants import OBS_STATE

from lerobot_policy_jepawam.data.feature_cache import FORMAT_VERSION, FeatureCache
from lerobot_policy_jepawam.policies.jepa_wam import modeling_jepawam
from lerobot_policy_jepawam.policies.jepa_wam.modeling_jepawam import JepaWamPolicy
from lerobot_policy_jepawam.policies.pi05_jepa.modeling_pi05jepa import PI05JepaPolicy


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
           *_policy_flags(backbones), f"--dataset.repo_id={TOY_REPO}", f"--dataset.root={data}", "--batch_size=2",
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
    policy, pre, meta = dataset_policy(dataset_config(backbones), data)
    build_cache(tmp_path / "cache", policy, pre, meta, data)
    return tmp_path / "cache", policy


def _open(cache_dir, policy) -> FeatureCache:
    from lerobot_policy_jepawam.data.feature_cache import describe

    cache = FeatureCache(cache_dir)
    cache.check(describe(policy.model.encoder, policy.config.camera_keys, policy.config.future_offset,
                         ("current", "target"), policy._dataset_meta))
    return cache


def test_every_shard_is_recorded_and_an_intact_cache_opens(cache):
    cache_dir, policy = cache
    meta = json.loads((cache_dir / "meta.json").read_text())
    shards = [f"{c}/{i:05d}.npy" for c in ("current", "target") for i in range(3)]
    assert meta["format"] == FORMAT_VERSION and sorted(meta["shards"]) == shards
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
    (cache_dir / "meta.json").write_text(json.dumps({**meta, "format": FORMAT_VERSION - 1}))
    with pytest.raises(ValueError, match=f"format: cache has {FORMAT_VERSION - 1}, needed {FORMAT_VERSION}"):
        _open(cache_dir, policy)


# --- evaluation -------------------------------------------------------------------------------------------------


FETCH_CAMERAS = ["observation.images.front", "observation.images.side"]


@pytest.fixture
def fetch_checkpoint(make_config, tmp_path):
    """A tiny untrained JEPA-WAM for the Fetch env's features, saved with its processors."""
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_policy_jepawam.sim.tasks import STATE_DIM as FETCH_STATE

    config = make_config(camera_keys=FETCH_CAMERAS, input_features={
        **{cam: PolicyFeature(FeatureType.VISUAL, (3, 48, 48)) for cam in FETCH_CAMERAS},
        OBS_STATE: PolicyFeature(FeatureType.STATE, (FETCH_STATE,))})
    torch.manual_seed(0)
    policy = JepaWamPolicy(config)
    policy.save_pretrained(tmp_path / "ckpt")
    for processor in make_pre_post_processors(config, dataset_stats=None):
        processor.save_pretrained(tmp_path / "ckpt")
    return tmp_path / "ckpt"


def _eval_actions(checkpoint, out, batch_size, monkeypatch) -> tuple[list[np.ndarray], list[str]]:
    """lerobot-eval in this process: each episode's actions (steps, action_dim), and the instructions seen."""
    from lerobot.scripts import lerobot_eval

    rollouts, tasks = [], []
    reset, select = JepaWamPolicy.reset, JepaWamPolicy.select_action

    def record_reset(self):
        rollouts.append([])
        reset(self)

    def record_select(self, batch, noise=None):
        action = select(self, batch, noise)
        rollouts[-1].append(action.clone())
        tasks.extend(batch["task"])
        return action

    monkeypatch.setattr(JepaWamPolicy, "reset", record_reset)
    monkeypatch.setattr(JepaWamPolicy, "select_action", record_select)
    run_all = lerobot_eval.eval_policy_all  # without rendering videos, which only cost time here
    monkeypatch.setattr(lerobot_eval, "eval_policy_all", lambda **kw: run_all(**kw | {"max_episodes_rendered": 0}))
    monkeypatch.setattr(sys, "argv", [
        "lerobot-eval", f"--policy.path={checkpoint}", "--policy.device=cpu", "--env.type=jepawam_fetch",
        "--env.task=all", "--env.image_size=48", "--env.episode_length=5", "--eval.n_episodes=4",
        f"--eval.batch_size={batch_size}", "--seed=7", f"--output_dir={out}"])
    lerobot_eval.main()
    rollouts = [torch.stack(steps, 1).numpy() for steps in rollouts if steps]  # (rows, steps, action_dim)
    return [episode for rollout in rollouts for episode in rollout], tasks


@pytest.mark.slow  # ~1 min of CPU: lerobot-eval starts a process per env at batch size 4
def test_eval_gives_each_episode_the_same_actions_at_batch_size_4_as_at_1(fetch_checkpoint, tmp_path, monkeypatch):
    together, tasks = _eval_actions(fetch_checkpoint, tmp_path / "b4", 4, monkeypatch)
    alone, _ = _eval_actions(fetch_checkpoint, tmp_path / "b1", 1, monkeypatch)
    assert len({len(task) for task in tasks}) > 1  # one batch held instructions of different lengths
    assert len(together) == len(alone) == 4
    for episode, (a, b) in enumerate(zip(together, alone, strict=True)):
        np.testing.assert_allclose(a[: len(b)], b, atol=1e-5, err_msg=f"episode {episode}")
    assert not np.allclose(together[0], together[1])  # episodes do not share their noise


def test_select_action_noise_is_per_episode_and_ignores_its_batch_mates(make_config):
    """The same observation draws the same chunks alone or beside another one; after reset, again the same."""
    torch.manual_seed(0)
    policy = JepaWamPolicy(make_config()).eval()
    pair = observation(make_batch())
    first = {k: v[:1] for k, v in pair.items()}
    runs = []
    for obs in (pair, first, pair):
        policy.reset()
        runs.append(torch.stack([policy.select_action(obs) for _ in range(4)]))  # two chunks
    torch.testing.assert_close(runs[0][:, :1], runs[1], atol=1e-5, rtol=1e-5)
    assert torch.equal(runs[0], runs[2])
