"""`jepawam-diagnose`, the paper's analyses of the frozen targets: each probe on synthetic features whose answer is
known (a gap or residual that the features encode linearly is decoded near-perfectly, future-only features are at
chance by construction), the protocol's samples and splits, the frame reader against LeRobot's loader, and one run
of the console script on a dataset of a moving square, whose RGB change the joint target's r_p must follow."""

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import BIN, tiny_overrides

from lerobot_policy_jepawam.diagnostics import bootstrap, probes, sampling, spatial
from lerobot_policy_jepawam.diagnostics.features import Features
from lerobot_policy_jepawam.diagnostics.ridge import r2_per_output
from lerobot_policy_jepawam.diagnostics.sampling import Episode

CAMERA = "observation.images.front"
SQUARE_REPO = "local/moving_square"


def episodes(per_task: int = 10, length: int = 40, tasks=("reach", "push")) -> list[Episode]:
    specs = [(task, length) for _ in range(per_task) for task in tasks]
    starts = np.cumsum([0] + [n for _, n in specs])
    return [Episode(i, task, int(starts[i]), n) for i, (task, n) in enumerate(specs)]


def features(design, frame=None, pair_joint=None, transition_joint=None, seed: int = 0) -> Features:
    """Features of `design`: per-frame `frame(global_index)` and the given joint ones, noise where not given."""
    rng = np.random.default_rng(seed)
    index = np.unique(np.concatenate([design.frames_of(e) for e in range(len(design.episodes))]))
    frame_pooled = np.stack([frame(i) for i in index]) if frame else rng.standard_normal((len(index), 8))
    empty = np.zeros((0,))
    return Features(frame_index=index, frame_pooled=frame_pooled,
                    pair_joint=rng.standard_normal((len(design.pair_gap), 8)) if pair_joint is None else pair_joint,
                    transition_joint=(rng.standard_normal((len(design.transition_start), 8))
                                      if transition_joint is None else transition_joint),
                    spatial_transition=empty, spatial_residual=empty, rgb_change=empty, figure_transition=empty,
                    figure_frames=empty)


def resamples(design) -> np.ndarray:
    return bootstrap.resample_counts(int((design.split == sampling.TEST).sum()), seed=0)


def test_a_gap_step_keeps_the_papers_seconds_at_the_datasets_fps():
    assert sampling.gap_frames(sampling.PAPER_GAP_SECONDS, 25) == 10  # RoboTwin: the paper's frame counts
    assert sampling.gap_frames(sampling.PAPER_GAP_SECONDS, 80) == 32  # MetaWorld
    assert sampling.design(episodes(length=200), 32, seed=0).delta == 160


def test_the_design_splits_each_tasks_episodes_60_20_20_and_pairs_inside_episodes():
    eps = episodes(per_task=50, length=60) + [Episode(100, "reach", 6000, 11)]  # too short for 2-frame steps
    d = sampling.design(eps, step=2, seed=3)
    assert d.left_out == {sampling.SHORT: 1}
    for task in ("reach", "push"):
        roles = [role for e, role in zip(d.episodes, d.split, strict=True) if e.task == task]
        assert np.bincount(roles).tolist() == [30, 10, 10]  # the paper's 30 / 10 / 10 of 50
    start = np.array([e.start for e in d.episodes])
    end = start + np.array([e.length for e in d.episodes])
    assert (d.pair_current >= start[d.pair_episode]).all() and (d.pair_future < end[d.pair_episode]).all()
    assert (d.pair_future - d.pair_current == d.pair_gap * 2).all()
    futures = d.pair_future.reshape(-1, sampling.GAP_STEPS)  # six gaps per anchor, all with the same future
    assert (futures == futures[:, :1]).all() and len(futures) == 2 * len(d.episodes)
    assert (d.transition_start >= start[d.transition_episode]).all()
    assert (d.transition_end < end[d.transition_episode]).all() and len(d.transition_start) == 5 * len(d.episodes)
    with pytest.raises(ValueError, match="no task has 3 episodes of at least 62 frames"):
        sampling.design(eps, step=12, seed=3)


def test_features_from_which_the_gap_is_linear_decode_it_and_future_only_is_exactly_at_chance():
    d = sampling.design(episodes(), step=2, seed=0)
    rng = np.random.default_rng(1)
    joint = np.eye(6)[d.pair_gap] @ rng.standard_normal((6, 16)) + 0.01 * rng.standard_normal((len(d.pair_gap), 16))
    result = probes.gap_decoding(features(d, pair_joint=joint), d, resamples(d))
    assert result["joint"]["value"] > 95 and result["joint"]["ci"][0] > 90
    chance = 100 / 6  # the same future frame for all six gaps of an anchor: one prediction, one right
    assert result["future"]["value"] == pytest.approx(chance) and result["future"]["ci"] == pytest.approx([chance] * 2)
    assert np.array(result["joint"]["confusion"]).sum() == result["test_pairs"] == 4 * 2 * 6  # 4 test episodes
    assert result["joint_minus_endpoint_diff"]["value"] == pytest.approx(
        result["joint"]["value"] - result["endpoint_diff"]["value"])


def test_gap_regression_from_features_linear_in_the_gap_reaches_unseen_gaps():
    d = sampling.design(episodes(), step=2, seed=0)
    rng = np.random.default_rng(1)
    starts = np.array([e.start for e in d.episodes])

    def frame(i):  # its time in its episode, and noise: the endpoint difference holds the gap in frames
        return np.r_[i - starts[np.searchsorted(starts, i, side="right") - 1], rng.standard_normal(3)]

    joint = d.pair_gap[:, None] * rng.standard_normal(4) + 0.01 * rng.standard_normal((len(d.pair_gap), 4))
    result = probes.unseen_gap(features(d, frame=frame, pair_joint=joint), d, resamples(d))
    assert result["train_gaps_frames"] == [0, 4, 8]
    for name in ("joint", "endpoint_diff"):  # 2 and 6 frames interpolated, 10 extrapolated
        assert result[name]["overall"]["value"] < 0.1 and result[name]["10"]["value"] < 0.1


def test_a_residual_or_displacement_linear_in_the_features_gives_r2_near_one():
    d = sampling.design(episodes(), step=2, seed=0)
    rng = np.random.default_rng(2)
    states = np.cumsum(rng.standard_normal((d.episodes[-1].start + d.episodes[-1].length, 3)), 0)
    residual = probes.residual_target(states, d).reshape(len(d.transition_start), -1)  # 9 steps x 3
    joint = residual @ rng.standard_normal((residual.shape[1], 40))
    f = features(d, frame=lambda i: np.r_[states[i], rng.standard_normal(2)], transition_joint=joint)
    counts = resamples(d)
    result = probes.residual_trajectory(f, d, states, counts)
    assert result["steps"] == 9 and result["joint"]["value"] > 0.99 and result["endpoint_diff"]["value"] < 0.3
    assert result["joint_minus_endpoint_diff"]["steps_joint_better"] == 9
    assert result["joint_minus_endpoint_diff"]["ci"][0] > 0.5
    # The endpoint difference of features holding the state is the displacement itself.
    displacement = probes.endpoint_displacement(f, d, states, counts)
    assert displacement["endpoint_diff"]["value"] > 0.99 and displacement["joint"]["value"] < 0.3


def test_bootstrap_statistics_on_the_test_set_itself_are_the_plain_ones():
    rng = np.random.default_rng(0)
    episode = np.repeat(np.arange(5), 4)
    values, target = rng.standard_normal(20), rng.standard_normal((20, 3))
    prediction = target + 0.5 * rng.standard_normal((20, 3))
    identity = bootstrap.identity(5)
    assert bootstrap.ratio(identity, values, np.ones(20), episode)[0] == pytest.approx(values.mean())
    np.testing.assert_allclose(bootstrap.r2(identity, target, prediction, episode)[0],
                               r2_per_output(target, prediction))
    counts = bootstrap.resample_counts(5, seed=0)
    assert counts.shape == (bootstrap.RESAMPLES, 5) and (counts.sum(1) == 5).all()
    assert (counts == bootstrap.resample_counts(5, seed=0)).all()
    for row in counts[:20]:  # the lower median of the resample's samples
        drawn = np.sort(np.repeat(values, row[episode].astype(int)))
        assert bootstrap.median(row[None], values, episode)[0] == drawn[(len(drawn) - 1) // 2]


def test_spatial_maps_are_in_the_encoders_patch_order_and_correlate_with_the_change():
    joint = torch.randn(2, 16, 8)
    assert spatial.residual_maps(joint, joint, joint).abs().max() < 1e-6
    current, future = torch.zeros(1, 3, 64, 64), torch.zeros(1, 3, 64, 64)
    future[..., :16, 48:] = 1.0  # the top-right 16-px patch of a 4 x 4 grid
    change = spatial.rgb_change(current, future, patch_size=16)
    assert change.shape == (1, 16) and change.argmax() == 3
    rng = np.random.default_rng(0)
    maps = rng.random((6, 16))
    result = spatial.spatial_diagnostic(np.repeat(maps[:, None], 3, 1), 2 * maps + 1, np.arange(6) // 2,
                                        bootstrap.resample_counts(3, seed=0))
    assert result["static_current"]["median"] == pytest.approx(1.0) and result["static_future"]["ci"][0] > 0.99


def test_the_frame_reader_decodes_one_camera_of_a_video_dataset_as_lerobot_does(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_policy_jepawam.diagnostics.frames import CameraFrames, episodes_of

    cameras = ["observation.images.a", "observation.images.b"]
    spec = {"dtype": "video", "shape": (32, 32, 3), "names": ["height", "width", "channels"]}
    ds = LeRobotDataset.create("local/video", fps=10, features={c: spec for c in cameras}, root=tmp_path / "video",
                               use_videos=True, video_backend="pyav")
    for episode in range(2):
        for i in range(6):
            ds.add_frame({c: np.full((32, 32, 3), 20 * i + 100 * k + 10 * episode, np.uint8)
                          for k, c in enumerate(cameras)} | {"task": "x"})
        ds.save_episode()
    ds.finalize()
    ds = LeRobotDataset("local/video", root=tmp_path / "video", video_backend="pyav")
    frames = np.array([7, 9, 11])
    read = CameraFrames(ds, cameras[1]).read(episodes_of(ds.meta)[1], frames)
    torch.testing.assert_close(read, torch.stack([ds[int(i)][cameras[1]] for i in frames]))


def write_moving_square(root: Path, episodes_per_task: int = 6, length: int = 14, size: int = 48) -> Path:
    """A yellow square moving right a pixel a frame on a sine-wave path, recorded at 5 fps: a gap step of the
    paper's 0.4 s is 2 frames and δ is 10. The state is the square's position."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {CAMERA: {"dtype": "image", "shape": (size, size, 3), "names": ["height", "width", "channels"]},
                "observation.state": {"dtype": "float32", "shape": (2,), "names": None},
                "action": {"dtype": "float32", "shape": (2,), "names": None}}
    ds = LeRobotDataset.create(SQUARE_REPO, fps=5, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for episode in range(2 * episodes_per_task):
        x0, y0, phase = rng.integers(0, size - 8 - length), rng.integers(10, size - 18), rng.uniform(0, 2 * np.pi)
        for t in range(length):
            x, y = x0 + t, int(round(y0 + 6 * np.sin(phase + 2 * np.pi * t / length)))
            image = np.full((size, size, 3), 30, np.uint8)
            image[y:y + 8, x:x + 8] = (230, 200, 40)
            ds.add_frame({CAMERA: image, "observation.state": np.array([x, y], np.float32),
                          "action": np.zeros(2, np.float32), "task": ("reach", "push")[episode % 2]})
        ds.save_episode()
    ds.finalize()
    return root


@pytest.fixture(scope="module")
def square(tmp_path_factory) -> Path:
    return write_moving_square(tmp_path_factory.mktemp("square") / "data")


def flags(square: Path, backbones, out: Path, *more: str) -> list[str]:
    return [f"--dataset.repo_id={SQUARE_REPO}", f"--dataset.root={square}", f"--output_dir={out}",
            "--policy.vjepa_preset=vit_tiny", f"--policy.vjepa_checkpoint={backbones.vjepa}", "--device=cpu", *more]


@pytest.mark.slow  # an interpreter importing LeRobot, then the five analyses: ~25 s
def test_console_script_writes_the_reports_and_a_second_run_reencodes_nothing(square, backbones, tmp_path,
                                                                               capsys):
    from lerobot_policy_jepawam.cli.common import parse
    from lerobot_policy_jepawam.cli.diagnose import DiagnoseConfig, diagnose

    out = tmp_path / "out"
    run = subprocess.run([str(BIN / "jepawam-diagnose"), *flags(square, backbones, out)], capture_output=True,
                         text=True, timeout=600, env=os.environ | {"HF_HUB_OFFLINE": "1"})
    assert run.returncode == 0, run.stderr[-3000:]
    for noise in ("Traceback", "torchcodec", "WARNING"):
        assert noise not in run.stdout + run.stderr, noise
    assert "V-JEPA features" in run.stderr and "| Future only | 16.7 | 16.7, 16.7 | 16.7 |" in run.stdout
    results = json.loads((out / "diagnostics.json").read_text())
    assert set(results) == {"settings", *probes.PROBES}
    assert (results["settings"]["gap_step_frames"], results["settings"]["delta_frames"]) == (2, 10)
    assert results["gap"]["future"]["value"] == pytest.approx(100 / 6)  # the future is the same for all six gaps
    assert results["spatial"]["static_current"]["median"] > 0.5  # r_p is where the square moved
    for figure in ("gap_confusion.png", "spatial.png"):
        assert (out / figure).read_bytes().startswith(b"\x89PNG")
    assert "## (e) Spatial diagnostic" in (out / "diagnostics.md").read_text()
    (cached,) = (out / "features").glob("*.npz")
    written = cached.stat().st_mtime_ns

    again = diagnose(parse(DiagnoseConfig, flags(square, backbones, out, "--probes=gap,spatial")))
    assert f"features read from {cached}" in capsys.readouterr().out and cached.stat().st_mtime_ns == written
    assert set(again) == {"settings", "gap", "spatial"} and again["gap"] == results["gap"]


@pytest.mark.parametrize(("flag", "reason"), [
    ("--gap_seconds=10", "--gap_seconds=10.0 is 50 frames at 5 fps"),
    ("--camera=observation.images.side", "--camera=observation.images.side is not a camera"),
    ("--probes=gap,flow", "--probes=gap,flow: choose a comma list from"),
    ("--policy.vjepa_preset=vit_tiny_96", "does not fit the configured encoder"),
])
def test_bad_input_is_one_line_naming_the_flag(square, backbones, tmp_path, flag, reason):
    from lerobot_policy_jepawam.cli.common import parse
    from lerobot_policy_jepawam.cli.diagnose import DiagnoseConfig, diagnose

    with pytest.raises(SystemExit) as exited:
        diagnose(parse(DiagnoseConfig, flags(square, backbones, tmp_path, flag)))
    assert reason in exited.value.code and "\n" not in exited.value.code


# --- the policy's own prediction (`--policy.path`) ----------------------------------------------------------------

def square_config(backbones, **overrides):
    """The tiny policy on the moving square: its camera, its 2-D state and action, and δ = the design's 10 frames."""
    from lerobot.configs.types import FeatureType, PolicyFeature

    from lerobot_policy_jepawam.policies.jepa_wam.configuration_jepawam import JepaWamConfig

    features = dict(input_features={CAMERA: PolicyFeature(FeatureType.VISUAL, (3, 48, 48)),
                                    "observation.state": PolicyFeature(FeatureType.STATE, (2,))},
                    output_features={"action": PolicyFeature(FeatureType.ACTION, (2,))})
    return JepaWamConfig(**tiny_overrides(backbones) | features | dict(
        camera_keys=[CAMERA], device="cpu", push_to_hub=False, future_offset=10) | overrides)


@pytest.fixture(scope="module")
def square_policy(square, backbones, tmp_path_factory) -> Path:
    """A tiny jepa_wam checkpoint as lerobot-train saves it, untrained, whose train_config.json names the square."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    directory = tmp_path_factory.mktemp("square_policy") / "pretrained_model"
    meta = LeRobotDataset(SQUARE_REPO, root=square).meta
    torch.manual_seed(0)
    config = square_config(backbones)
    policy = make_policy(config, ds_meta=meta)
    for part in (policy, *make_pre_post_processors(config, dataset_stats=meta.stats)):
        part.save_pretrained(directory)
    (directory / "train_config.json").write_text(json.dumps({"dataset": {"repo_id": SQUARE_REPO,
                                                                         "root": str(square)}}))
    return directory


def policy_flags(square: Path, checkpoint: Path, out: Path, *more: str) -> list[str]:
    return [f"--dataset.repo_id={SQUARE_REPO}", f"--dataset.root={square}", f"--output_dir={out}",
            f"--policy.path={checkpoint}", "--device=cpu", "--probes=residual,displacement", *more]


def diagnosed(*flags: str) -> dict:
    from lerobot_policy_jepawam.cli.common import parse
    from lerobot_policy_jepawam.cli.diagnose import DiagnoseConfig, diagnose

    return diagnose(parse(DiagnoseConfig, list(flags)))


def test_the_policys_prediction_is_its_training_forwards_head_output_on_the_same_transitions(
        square, square_policy, tmp_path):
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_policy_jepawam.diagnostics import prediction
    from lerobot_policy_jepawam.diagnostics.features import load_or_encode
    from lerobot_policy_jepawam.diagnostics.frames import episodes_of

    results = diagnosed(*policy_flags(square, square_policy, tmp_path))
    section = results["prediction"]
    assert section["settings"]["training_data"] == {"dataset": "same", "trained_repo_id": SQUARE_REPO,
                                                    "trained_root": str(square), "trained_episodes_by_split": [8, 2, 2]}
    text = (tmp_path / "diagnostics.md").read_text()
    cosine = section["cosine"]["prediction"]
    assert "## The policy's own prediction" in text and "**In sample**" in text
    low, high = cosine["ci"]
    assert f"| The policy's prediction Ŷ | {cosine['value']:.3f} | {low:.3f}, {high:.3f} |" in text
    # The frozen joint target's R² in the section is the frozen analysis' own, on the same resamples.
    assert section["residual"]["joint"] == results["residual"]["joint"]
    assert section["displacement"]["joint"] == results["displacement"]["joint"]

    def stored(file: str, kind):
        found, reused = load_or_encode(Path(file), json.loads(str(np.load(file)["settings"])), None, kind)
        assert reused
        return found

    own = stored(section["settings"]["features"], prediction.PolicyFeatures)
    # Y as the policy computes it is the frozen analyses' joint target, transition by transition.
    np.testing.assert_allclose(own.target_pooled, stored(results["settings"]["features"], Features).transition_joint,
                               rtol=1e-4, atol=1e-5)
    # The same transitions as lerobot-train loads them, through the saved preprocessor and the training forward.
    config = prediction.load_config(str(square_policy))
    policy, preprocessor = prediction.load_policy(config, str(square_policy), "cpu")
    meta = LeRobotDataset(SQUARE_REPO, root=square).meta
    dataset = LeRobotDataset(SQUARE_REPO, root=square, delta_timestamps=resolve_delta_timestamps(config, meta))
    design = sampling.design(episodes_of(meta), step=2, seed=0)
    test = np.flatnonzero(design.split[design.transition_episode] == sampling.TEST)
    batch = preprocessor(torch.utils.data.default_collate([dataset[int(t)] for t in design.transition_start[test]]))
    heads = []
    hook = policy.model.transition_head.register_forward_hook(lambda module, args, output: heads.append(output))
    with torch.no_grad():
        _, logs = policy.forward(batch)
        ours = prediction.prediction(policy, batch)
    hook.remove()
    torch.testing.assert_close(ours["prediction"], heads[0])
    np.testing.assert_allclose(own.prediction_pooled[test], heads[0].mean(1).numpy(), rtol=1e-4, atol=1e-5)
    assert 1 - own.cos_prediction[test].mean() == pytest.approx(logs["transition_loss"], abs=1e-5)
    assert np.isnan(own.cos_training_mean[design.split[design.transition_episode] == sampling.TRAIN]).all()


def test_a_head_that_outputs_its_target_has_cosine_one_and_the_joint_targets_r2(square, square_policy, tmp_path,
                                                                                  monkeypatch):
    from lerobot_policy_jepawam.models.transition_head import TransitionHead
    from lerobot_policy_jepawam.policies.jepa_wam.modeling_jepawam import JepaWamModel

    target, encode = {}, JepaWamModel.encode

    def keep_target(model, images, future):
        z_t, target["y"] = encode(model, images, future)
        return z_t, target["y"]

    monkeypatch.setattr(JepaWamModel, "encode", keep_target)
    monkeypatch.setattr(TransitionHead, "forward", lambda head, hidden: target["y"])
    section = diagnosed(*policy_flags(square, square_policy, tmp_path))["prediction"]
    cosine = section["cosine"]
    assert cosine["prediction"]["value"] == pytest.approx(1, abs=1e-5)
    assert cosine["prediction"]["ci"] == pytest.approx([1, 1], abs=1e-5)
    assert cosine["prediction_minus_copy_present"]["value"] > 0.01  # the static current is not the target
    for probe in ("residual", "displacement"):
        assert section[probe]["prediction"]["value"] == pytest.approx(section[probe]["joint"]["value"], abs=1e-4)
        assert section[probe]["joint_minus_prediction"]["value"] == pytest.approx(0, abs=1e-4)
    np.testing.assert_allclose(section["residual"]["prediction"]["per_step"], section["residual"]["joint"]["per_step"],
                               atol=1e-4)


@pytest.mark.parametrize(("checkpoint", "reason"), [
    ("vjepa_only", "trained with --policy.transition_loss_weight=0.0 (the 'V-JEPA only' ablation): it has no "
                   "transition head"),
    ("pi05_jepa", "a pi05_jepa checkpoint: its Ŷ comes from its future tokens"),
    ("missing", "no policy checkpoint could be read there"),
    ("with_encoder_flags", "probes the checkpoint's own encoder, its target's: drop --policy.vjepa_preset"),
])
def test_a_checkpoint_without_a_comparable_prediction_is_one_line_naming_the_flag(square, backbones, square_policy,
                                                                                 tmp_path, checkpoint, reason):
    from helpers import jepa_config

    directory, more = tmp_path / checkpoint, []
    if checkpoint == "vjepa_only":
        square_config(backbones, transition_loss_weight=0.0).save_pretrained(directory)
    elif checkpoint == "pi05_jepa":
        jepa_config().save_pretrained(directory)
    elif checkpoint == "with_encoder_flags":
        directory, more = square_policy, ["--policy.vjepa_preset=vit_tiny"]
    with pytest.raises(SystemExit) as exited:
        diagnosed(*policy_flags(square, directory, tmp_path / "out", *more))
    assert reason in exited.value.code and "--policy." in exited.value.code and "\n" not in exited.value.code
