"""Normalisation statistics: LeRobot 0.6.1's stored q01/q99 collapse on a dimension that is constant within each
episode; ours are the quantiles of all frames, cached by the dataset's fingerprint, saved in the processors,
and the normalised state is clamped. The fit check compares a policy with a state-only ridge and warns on
statistics that do not describe the data."""

import json
import logging
import os
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import (
    ACTION_DIM,
    CAMERAS,
    IMAGE_SIZE,
    STATE_DIM,
    TASKS,
    all_frames,
    assert_global_quantiles,
    jepa_config,
    saved_normaliser_stats,
)
from lerobot.datasets.io_utils import load_stats
from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
from lerobot.processor import PolicyProcessorPipeline
from lerobot.utils.constants import ACTION, OBS_STATE

from lerobot_policy_jepawam.data import statistics as ds_stats
from lerobot_policy_jepawam.policies.jepa_wam.processor_jepawam import ClampStateStep, make_jepa_wam_pre_post_processors

REPO = "local/jepawam_goal"
GOAL = 0  # the state dimension that is constant within each episode


@pytest.fixture(autouse=True)
def _cache_home(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))


def write_goal_dataset(root: Path, episodes: int = 6, length: int = 15, images: bool = False) -> Path:
    """State: a goal constant within each episode, then noise; action: a linear map of the state."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {OBS_STATE: {"dtype": "float32", "shape": (STATE_DIM,), "names": None},
                ACTION: {"dtype": "float32", "shape": (ACTION_DIM,), "names": None}}
    if images:
        features |= {cam: {"dtype": "image", "shape": (IMAGE_SIZE, IMAGE_SIZE, 3),
                           "names": ["height", "width", "channels"]} for cam in CAMERAS}
    ds = LeRobotDataset.create(REPO, fps=10, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    mix = rng.standard_normal((STATE_DIM, ACTION_DIM)).astype(np.float32) / 2
    for ep in range(episodes):
        goal = rng.uniform(-1, 1)
        for _ in range(length):
            state = np.concatenate([[goal], rng.standard_normal(STATE_DIM - 1)]).astype(np.float32)
            frame = {OBS_STATE: state, ACTION: state @ mix, "task": TASKS[ep % 2]}
            if images:
                frame |= {cam: rng.integers(0, 255, (IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8) for cam in CAMERAS}
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    return root


@pytest.fixture(scope="module")
def goal_data(tmp_path_factory) -> Path:
    return write_goal_dataset(tmp_path_factory.mktemp("goal") / "data")


def test_lerobot_collapses_a_per_episode_constant_dimension_and_ours_does_not(goal_data):
    stored = load_stats(goal_data)
    frames = all_frames(goal_data)
    goals = frames[OBS_STATE][:, GOAL]
    assert np.ptp(goals) > 0.5  # the goal varies between episodes ...
    assert stored[OBS_STATE]["q99"][GOAL] - stored[OBS_STATE]["q01"][GOAL] < 1e-6  # ... LeRobot's bounds do not
    assert np.abs(ds_stats.normalise(frames[OBS_STATE], stored[OBS_STATE])[:, GOAL]).max() > 1e4

    ours = ds_stats.global_statistics(goal_data, LeRobotDatasetMetadata(REPO, root=goal_data).features)
    assert_global_quantiles(ours.stats, goal_data)
    for key, x in frames.items():
        np.testing.assert_allclose(ours.stats[key]["mean"], x.mean(0), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(ours.stats[key]["min"], x.min(0))
        assert ours.stats[key]["count"][0] == len(x)
        normalised = ds_stats.normalise(x, ours.stats[key])
        assert np.isfinite(normalised).all() and np.abs(normalised).max() < 2.0
    assert ours.beyond_range[OBS_STATE] <= ds_stats.RANGE_TOLERANCE


def test_range_warning_fires_on_lerobot_stats_and_not_on_ours(goal_data, caplog):
    frames = all_frames(goal_data)
    stored = load_stats(goal_data)
    ours = ds_stats.global_statistics(goal_data, LeRobotDatasetMetadata(REPO, root=goal_data).features)
    caplog.clear()  # the reads above may log at DEBUG (filelock) when an earlier test left the root logger there
    with caplog.at_level(logging.WARNING):
        assert ds_stats.warn_if_out_of_range({k: ds_stats.beyond_range(x, ours.stats[k]) for k, x in frames.items()},
                                             "ours") == []
        assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
        bad = ds_stats.warn_if_out_of_range({k: ds_stats.beyond_range(x, stored[k]) for k, x in frames.items()},
                                            "stored")
    assert OBS_STATE in bad and any("observation.state" in r.getMessage() for r in caplog.records)


def test_cache_hits_by_fingerprint_and_misses_when_the_data_change(goal_data, tmp_path):
    root = Path(shutil.copytree(goal_data, tmp_path / "copy"))
    features = LeRobotDatasetMetadata(REPO, root=root).features
    first = ds_stats.global_statistics(root, features)
    second = ds_stats.global_statistics(root, features)
    assert not first.cached and second.cached
    assert_global_quantiles(second.stats, root)
    parquet = ds_stats.data_files(root)[0]
    os.utime(parquet, ns=(parquet.stat().st_atime_ns, parquet.stat().st_mtime_ns + 1))
    assert not ds_stats.global_statistics(root, features).cached
    renamed = {("observation.goal_state" if k == OBS_STATE else k): v for k, v in features.items()}
    assert ds_stats.fingerprint(root, renamed) != ds_stats.fingerprint(root, features)


def test_training_start_replaces_stored_stats_in_place(goal_data, tmp_path, caplog):
    meta = LeRobotDatasetMetadata(REPO, root=Path(shutil.copytree(goal_data, tmp_path / "copy")))
    stats = meta.stats
    image_like = {"mean": np.zeros(3)}
    stats["observation.images.front"] = image_like
    with caplog.at_level(logging.INFO):
        ds_stats.use_global_statistics(meta)
    assert meta.stats is stats and stats["observation.images.front"] is image_like  # other entries untouched
    assert_global_quantiles(stats, goal_data)
    assert any("all 90 frames" in r.getMessage() for r in caplog.records)
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]


def test_jepawam_stats_rewrites_meta_stats_json(goal_data, tmp_path, capsys, monkeypatch):
    from lerobot_policy_jepawam.cli import stats

    root = Path(shutil.copytree(goal_data, tmp_path / "copy"))
    before = load_stats(root)
    # What it reports as LeRobot's is what LeRobot stored: its aggregate of the per-episode stats.
    theirs = ds_stats.lerobot_statistics(root, [OBS_STATE, ACTION])
    for key in (OBS_STATE, ACTION):
        for name in ("q01", "q99", "mean"):
            np.testing.assert_allclose(theirs[key][name], before[key][name], rtol=1e-6, atol=1e-9)
    monkeypatch.setattr(sys, "argv", ["jepawam-stats", f"--dataset.repo_id={REPO}", f"--dataset.root={root}"])
    stats.main()
    after = load_stats(root)
    assert_global_quantiles(after, root)
    assert set(after) == set(before)
    out = capsys.readouterr().out
    assert "observation.state: LeRobot 0.6.1's per-episode averages 100.0%" in out and "hf upload" in out


def test_processor_normalises_with_global_stats_then_clamps_the_state(goal_data, make_config, tmp_path):
    import torch

    meta = LeRobotDatasetMetadata(REPO, root=Path(shutil.copytree(goal_data, tmp_path / "copy")))
    pre, _ = make_jepa_wam_pre_post_processors(make_config(), dataset_meta=meta)
    names = [type(s).__name__ for s in pre.steps]
    assert names[names.index("NormalizerProcessorStep") + 1] == "ClampStateStep"
    frames = all_frames(goal_data)
    out = pre({OBS_STATE: torch.from_numpy(frames[OBS_STATE]), ACTION: torch.from_numpy(frames[ACTION]),
               "task": ["t"] * len(frames[ACTION])})
    unclamped = ds_stats.normalise(frames[OBS_STATE], meta.stats[OBS_STATE])
    assert (np.abs(unclamped) > 1).any()  # there is something to clamp
    np.testing.assert_allclose(out[OBS_STATE].numpy(), np.clip(unclamped, -1, 1), atol=1e-5)
    assert torch.isfinite(out[ACTION]).all() and out[ACTION].abs().max() < 2.0

    pre.save_pretrained(tmp_path / "ckpt")
    assert "jepa_wam_clamp_state" in (tmp_path / "ckpt" / "policy_preprocessor.json").read_text()
    reloaded = PolicyProcessorPipeline.from_pretrained(tmp_path / "ckpt", config_filename="policy_preprocessor.json")
    assert any(isinstance(s, ClampStateStep) for s in reloaded.steps)
    assert_global_quantiles(saved_normaliser_stats(tmp_path / "ckpt"), goal_data)


def test_pi05_jepa_clamps_the_state_before_its_state_tokens(tmp_path):
    from lerobot_policy_jepawam.policies.pi05_jepa.processor_pi05jepa import make_pi05_jepa_pre_post_processors
    from lerobot_policy_jepawam.testing.tiny import write_tiny_paligemma_tokenizer

    tokenizer = write_tiny_paligemma_tokenizer(tmp_path / "tok", corpus=["pick up the block"])
    pre, _ = make_pi05_jepa_pre_post_processors(jepa_config(tokenizer_name=str(tokenizer)))
    names = [type(s).__name__ for s in pre.steps]
    assert names[names.index("NormalizerProcessorStep") + 1] == "ClampStateStep"


def test_fit_check_compares_with_a_state_ridge_and_warns_on_lerobot_stats(make_config, tmp_path, capsys,
                                                                          monkeypatch):
    import torch
    from lerobot.policies.factory import make_policy

    from lerobot_policy_jepawam.cli.fit_check import fit_report, main

    root = write_goal_dataset(tmp_path / "data", episodes=6, length=10, images=True)
    meta = LeRobotDatasetMetadata(REPO, root=root)
    stored = load_stats(root)
    torch.manual_seed(0)
    policy = make_policy(make_config(), ds_meta=meta)  # the policy corrects `meta.stats`, as in lerobot-train
    ckpt = tmp_path / "ckpt"
    policy.save_pretrained(ckpt)
    for pipeline in make_jepa_wam_pre_post_processors(policy.config, dataset_stats=meta.stats):
        pipeline.save_pretrained(ckpt)
    report = fit_report(ckpt, REPO, root, heldout_every=3, max_frames=6)
    assert report.heldout_episodes == [2, 5] and report.heldout_in_training and report.frames == 6
    assert sorted(report.by_task) == sorted(TASKS) and [t["frames"] for t in report.by_task.values()] == [3, 3]
    assert report.policy_mse == pytest.approx(np.mean([t["policy_mse"] for t in report.by_task.values()]))
    assert report.ridge_mse < 0.1 * report.mean_action_mse  # the action is a linear map of the state
    assert np.isfinite(report.policy_mse) and report.warnings == []

    for pipeline in make_jepa_wam_pre_post_processors(policy.config, dataset_stats=stored):
        pipeline.save_pretrained(ckpt)
    monkeypatch.setattr(sys, "argv", ["jepawam-fit-check", f"--policy.path={ckpt}", f"--dataset.repo_id={REPO}",
                                      f"--dataset.root={root}", "--heldout_every=3", "--max_frames=2",
                                      f"--json={tmp_path / 'report.json'}"])
    main()
    report = json.loads((tmp_path / "report.json").read_text())
    assert OBS_STATE in report["warnings"] and report["beyond_range"][OBS_STATE] > 0.5
    out = capsys.readouterr().out
    assert "state-only ridge" in out and all(f"{task!r} (1 frames)" in out for task in TASKS)
