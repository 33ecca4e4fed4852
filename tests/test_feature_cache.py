"""The frozen-feature cache: what training reads from it equals what it would have encoded, a cache made
with other settings is refused, and an interrupted build resumes where it stopped."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import (
    CAMERAS,
    TOY_REPO,
    build_cache,
    dataset_config,
    dataset_policy,
    jepa_config,
    training_batch,
    write_dataset,
)
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_pre_post_processors

from lerobot_policy_jepawam.cli.cache import frame_batches
from lerobot_policy_jepawam.data.camera_reads import reads_no_cameras
from lerobot_policy_jepawam.data.feature_cache import FeatureCache, build
from lerobot_policy_jepawam.models.representation import encode_current, joint_target
from lerobot_policy_jepawam.policies.jepa_wam.camera_frames import camera_frames


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("cache_test") / "data", episodes=2, length=10)


@pytest.mark.parametrize("dtype", ["float16", "bfloat16"])
def test_cached_features_and_losses_match_on_the_fly(backbones, data, tmp_path, dtype):
    policy, pre, meta = dataset_policy(dataset_config(backbones), data)
    build_cache(tmp_path / "cache", policy, pre, meta, data, dtype=dtype)
    indices = [0, 7, 9, 12, 19]  # across shards, and frames whose t+δ is clamped at the episode's end
    live = pre(training_batch(policy.config, meta, data, indices))
    images, future = camera_frames(policy.config, live)
    cache = FeatureCache(tmp_path / "cache")
    tol = dict(rtol=1e-2, atol=1e-2) if dtype == "float16" else dict(rtol=4e-2, atol=4e-2)
    assert torch.allclose(cache.lookup("current", live["index"], "cpu"), encode_current(policy.model.encoder, images),
                          **tol)
    assert torch.allclose(cache.lookup("target", live["index"], "cpu"),
                          joint_target(policy.model.encoder, images, future), **tol)

    cached_cfg = dataset_config(backbones, feature_cache=str(tmp_path / "cache"))
    assert cached_cfg.observation_delta_indices is None  # the future frame is not decoded any more
    cached_policy, cached_pre, _ = dataset_policy(cached_cfg, data)
    cached_policy.load_state_dict(policy.state_dict())
    cached = cached_pre(training_batch(cached_cfg, meta, data, indices))
    policy.train(), cached_policy.train()
    _, live_logs = policy.forward(live)
    _, cached_logs = cached_policy.forward(cached)
    for name in ("action_loss", "transition_loss"):
        assert cached_logs[name] == pytest.approx(live_logs[name], rel=tol["rtol"])


def test_a_cache_made_with_other_settings_is_refused(backbones, data, tmp_path):
    policy, pre, meta = dataset_policy(dataset_config(backbones), data)
    build_cache(tmp_path / "cache", policy, pre, meta, data)
    batch = pre(training_batch(dataset_config(backbones, feature_cache="x"), meta, data, [0, 1]))

    cached = str(tmp_path / "cache")
    other_offset, _, _ = dataset_policy(dataset_config(backbones, future_offset=5, feature_cache=cached), data)
    with pytest.raises(ValueError, match="future_offset: cache has 3, needed 5"):
        other_offset.forward(batch)

    other_weights, _, _ = dataset_policy(dataset_config(backbones, feature_cache=cached), data)
    with torch.no_grad():
        other_weights.model.encoder.patch_embed.proj.weight.add_(1e-3)
    with pytest.raises(ValueError, match="encoder_sha256"):
        other_weights.forward(batch)

    other_numerics, _, _ = dataset_policy(dataset_config(backbones, vjepa_numerics="release_bf16",
                                                         feature_cache=cached), data)
    with pytest.raises(ValueError, match="encoder: cache has .*float32.*needed .*bfloat16"):
        other_numerics.forward(batch)

    unknown, _, _ = dataset_policy(dataset_config(backbones, feature_cache=str(tmp_path / "missing")), data)
    with pytest.raises(FileNotFoundError, match="jepawam-cache"):
        unknown.forward(batch)


def test_a_bf16_policy_reads_a_cache_built_in_fp32_and_builds_its_own(backbones, data, tmp_path, monkeypatch):
    from lerobot_policy_jepawam.policies.jepa_wam import precision

    policy, pre, meta = dataset_policy(dataset_config(backbones), data)
    build_cache(tmp_path / "fp32", policy, pre, meta, data)
    monkeypatch.setattr(precision, "cpu_has_native", lambda dtype: True)
    half, _, _ = dataset_policy(dataset_config(backbones, dtype="bfloat16", feature_cache=str(tmp_path / "fp32")), data)
    half.load_state_dict(policy.state_dict())
    assert half.model.encoder.blocks[0].attn.qkv.weight.dtype == torch.bfloat16  # held, yet the same weights' hash
    batch = pre(training_batch(half.config, meta, data, [0, 5]))
    _, logs = half.train().forward(batch)
    assert logs["transition_loss"] > 0

    build_cache(tmp_path / "bf16", half, pre, meta, data)  # from the held encoder, under its bf16 autocast
    fp32_cache, bf16_cache = FeatureCache(tmp_path / "fp32"), FeatureCache(tmp_path / "bf16")
    assert bf16_cache.meta["encoder_sha256"] == fp32_cache.meta["encoder_sha256"]
    index = torch.arange(20)
    for content in ("current", "target"):
        assert torch.allclose(bf16_cache.lookup(content, index, "cpu"), fp32_cache.lookup(content, index, "cpu"),
                              rtol=5e-2, atol=5e-2)


def test_an_interrupted_build_resumes_without_redoing_finished_shards(backbones, data, tmp_path):
    policy, pre, meta = dataset_policy(dataset_config(backbones), data)
    build_cache(tmp_path / "whole", policy, pre, meta, data)

    plan = policy.config.cache_plan()
    dataset = LeRobotDataset(TOY_REPO, root=data, delta_timestamps=plan.delta_timestamps(meta), return_uint8=True)
    frames = frame_batches(dataset, pre, plan, batch_size=4, num_workers=0)
    calls = []

    def interrupted(lo, hi):
        calls.append(lo)
        if lo >= 8:
            raise KeyboardInterrupt
        yield from frames(lo, hi)

    with pytest.raises(KeyboardInterrupt):
        build_cache(tmp_path / "cache", policy, pre, meta, data, frames=interrupted)
    first = tmp_path / "cache" / "current" / "00000.npy"
    assert first.is_file() and not (tmp_path / "cache" / "current" / "00001.npy").exists()
    with pytest.raises(ValueError, match="incomplete"):
        FeatureCache(tmp_path / "cache").check({})
    stamp = first.stat().st_mtime_ns

    calls.clear()
    build_cache(tmp_path / "cache", policy, pre, meta, data,
                frames=lambda lo, hi: (calls.append(lo), frames(lo, hi))[1])
    assert calls == [8, 16] and first.stat().st_mtime_ns == stamp
    for content in ("current", "target"):
        for shard in range(3):
            name = f"{content}/{shard:05d}.npy"
            assert np.array_equal(np.load(tmp_path / "cache" / name), np.load(tmp_path / "whole" / name))
    meta_file = json.loads((tmp_path / "cache" / "meta.json").read_text())
    assert meta_file["dataset"]["total_frames"] == 20 and meta_file["camera_keys"] == policy.config.camera_keys


def test_pi05_jepa_reads_the_same_teacher_targets_from_the_cache(data, tmp_path):

    from lerobot_policy_jepawam.policies.pi05_jepa.modeling_pi05jepa import PI05JepaPolicy
    from lerobot_policy_jepawam.testing.tiny import tiny_pi05, write_tiny_paligemma_tokenizer, write_tiny_vjepa

    meta = LeRobotDataset(TOY_REPO, root=data).meta
    tokenizer = write_tiny_paligemma_tokenizer(tmp_path / "tok", corpus=["pick up the red block"])
    teacher = write_tiny_vjepa(tmp_path / "teacher.pt", preset="vit_tiny", seed=3)
    settings = dict(tokenizer_name=str(tokenizer), tokenizer_max_length=48, future_offset=3,
                    vjepa_teacher_checkpoint=str(teacher), target_camera_keys=list(CAMERAS))
    live_cfg = jepa_config(**settings)
    pre, _ = make_pre_post_processors(live_cfg, dataset_stats=meta.stats)
    plan = live_cfg.cache_plan()
    dataset = LeRobotDataset(TOY_REPO, root=data, delta_timestamps=plan.delta_timestamps(meta))
    build(tmp_path / "cache", plan.describe(meta), plan.encoder,
          frame_batches(dataset, pre, plan, batch_size=4, num_workers=0), shard_size=8, show_progress=False)

    live_batch = pre(torch.utils.data.default_collate([dataset[i] for i in (0, 9, 15)]))
    cached_cfg = jepa_config(**settings, feature_cache=str(tmp_path / "cache"))
    assert cached_cfg.observation_delta_indices is None  # the t+δ frame is not decoded any more
    with tiny_pi05():
        cached = PI05JepaPolicy(cached_cfg, dataset_meta=meta)
        expected = PI05JepaPolicy(live_cfg, dataset_meta=meta).world_model_target(live_batch)
    got = cached.world_model_target({"index": live_batch["index"]})
    assert got.shape == expected.shape and torch.allclose(got, expected, rtol=1e-2, atol=1e-2)
    assert not cached._teacher  # loaded only to check the cache's weights hash
    assert not reads_no_cameras(meta)  # PaliGemma encodes frame t: the training dataset still decodes it
