"""With a feature cache, the DataLoader workers of jepa_wam's training dataset decode no camera frame
(`data/camera_reads.py`): the samples keep everything else, the loss is the one on decoded frames, and the saved
checkpoint still deploys on camera frames. Any other dataset, jepawam-cache's included, decodes as LeRobot does."""

import json
import os
import pickle
from pathlib import Path
from unittest import mock

import pytest
import torch
from datasets.features import Image
from helpers import (
    BIN,
    CAMERAS,
    SUPPORT,
    TASKS,
    TOY_REPO,
    build_cache,
    dataset_config,
    dataset_policy,
    make_batch,
    observation,
    tiny_overrides,
    write_dataset,
)
from lerobot.datasets import dataset_reader
from lerobot.datasets.dataset_reader import DatasetReader
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_policy, make_pre_post_processors

from lerobot_policy_jepawam.data import camera_reads

FRAMES = [0, 5, 7, 9, 12]  # both episodes; 7 and 9: chunks padded at the first one's end


def training_dataset(config, data: Path, video: bool) -> LeRobotDataset:
    """The dataset as lerobot-train's `make_dataset` builds it for `config`."""
    meta = LeRobotDataset(TOY_REPO, root=data).meta
    return LeRobotDataset(TOY_REPO, root=data, delta_timestamps=resolve_delta_timestamps(config, meta),
                          return_uint8=True, **({"video_backend": "pyav"} if video else {}))


def read(dataset: LeRobotDataset) -> tuple[dict, int]:
    """FRAMES of `dataset`, collated, and the camera frames decoded for them."""
    with (mock.patch.object(Image, "decode_example", autospec=True, side_effect=Image.decode_example) as image,
          mock.patch.object(dataset_reader, "decode_video_frames",
                            side_effect=dataset_reader.decode_video_frames) as video):
        batch = torch.utils.data.default_collate([dataset[i] for i in FRAMES])
    return batch, image.call_count + video.call_count


@pytest.fixture(scope="module", params=["image", "video"])
def cached_run(request, backbones, tmp_path_factory):
    """(toy dataset root, its feature cache, whether its cameras are videos)."""
    root, video = tmp_path_factory.mktemp(f"camera_reads_{request.param}"), request.param == "video"
    data = write_dataset(root / "data", episodes=2, length=10, video=video)
    policy, pre, meta = dataset_policy(dataset_config(backbones), data)
    build_cache(root / "cache", policy, pre, meta, data)
    return data, root / "cache", video


def test_a_cached_runs_worker_reads_no_camera_and_trains_to_the_loss_of_decoded_frames(backbones, cached_run):
    data, cache, video = cached_run
    config = dataset_config(backbones, feature_cache=str(cache))
    trained, other = training_dataset(config, data, video), training_dataset(config, data, video)
    torch.manual_seed(0)
    policy = make_policy(config, ds_meta=trained.meta)  # as lerobot-train: the dataset's own metadata
    pre, _ = make_pre_post_processors(config, dataset_stats=trained.meta.stats)
    # What a spawned DataLoader worker is handed: each dataset pickled after the policy was made.
    in_worker, other_in_worker = pickle.loads(pickle.dumps(trained)), pickle.loads(pickle.dumps(other))
    assert type(in_worker.reader) is camera_reads.CameraFreeReader
    assert type(other_in_worker.reader) is type(trained.reader) is DatasetReader  # the other dataset; this process

    camera_free, decoded = read(in_worker)
    assert decoded == 0 and not set(CAMERAS) & camera_free.keys()
    frames, decoded = read(other_in_worker)
    assert decoded == len(FRAMES) * len(CAMERAS) and set(CAMERAS) <= frames.keys()
    assert camera_free.keys() == frames.keys() - set(CAMERAS)
    assert camera_free["action_is_pad"].any()  # padded chunks compared too
    for key, value in camera_free.items():
        assert torch.equal(value, frames[key]) if torch.is_tensor(value) else value == frames[key], key

    policy.train()
    loss, logs = policy.forward(pre(camera_free))
    loss_on_frames, logs_on_frames = policy.forward(pre(frames))  # same step, so the same noise and flow times
    assert loss.item() == loss_on_frames.item() and logs == logs_on_frames
    assert logs["transition_loss"] > 0
    # The config, which the checkpoint saves, keeps every camera: the policy deploys on camera frames.
    assert set(CAMERAS) <= policy.config.input_features.keys()


def test_only_jepa_wam_with_a_cache_marks_its_dataset(backbones, cached_run):
    data, cache, video = cached_run
    for config in (dataset_config(backbones), dataset_config(backbones, transition_loss_weight=0.0)):
        dataset = training_dataset(config, data, video)
        make_policy(config, ds_meta=dataset.meta)
        assert not camera_reads.reads_no_cameras(dataset.meta)
        assert type(pickle.loads(pickle.dumps(dataset)).reader) is DatasetReader
    ablated = dataset_config(backbones, transition_loss_weight=0.0, feature_cache=str(cache))  # Z_t alone cached
    dataset = training_dataset(ablated, data, video)
    make_policy(ablated, ds_meta=dataset.meta)
    assert type(pickle.loads(pickle.dumps(dataset)).reader) is camera_reads.CameraFreeReader


def forbid_decoding(worker_id: int) -> None:
    """A DataLoader worker in which any camera frame decoded raises."""

    def refuse(*args, **kwargs):
        raise RuntimeError("a camera frame was decoded")

    Image.decode_example = refuse
    dataset_reader.decode_video_frames = refuse


# One storage is enough here: the unpickled reader tested above for both is what a spawned worker holds.
@pytest.mark.parametrize("cached_run", ["image"], indirect=True)
def test_in_a_spawned_dataloader_worker_too(backbones, cached_run):
    data, cache, video = cached_run
    config = dataset_config(backbones, feature_cache=str(cache))
    trained, other = training_dataset(config, data, video), training_dataset(config, data, video)
    make_policy(config, ds_meta=trained.meta)
    both = torch.utils.data.ConcatDataset([trained, other])
    loader = torch.utils.data.DataLoader(both, batch_size=None, sampler=[3, len(trained) + 3], num_workers=1,
                                         multiprocessing_context="spawn", worker_init_fn=forbid_decoding)
    samples = iter(loader)
    sample = next(samples)
    assert int(sample["index"]) == 3 and not set(CAMERAS) & sample.keys()
    with pytest.raises(RuntimeError, match="a camera frame was decoded"):  # the other dataset decodes its frames
        next(samples)


@pytest.mark.slow
def test_lerobot_train_with_a_cache_decodes_no_frame_and_its_checkpoint_acts_on_frames(backbones, tmp_path):
    """End to end: jepawam-cache decodes the frames (given the training run's flags, `feature_cache` too), then
    lerobot-train with a spawned worker decodes none, and its checkpoint acts on camera frames."""
    import subprocess

    from lerobot.processor import PolicyProcessorPipeline

    from lerobot_policy_jepawam.policies.jepa_wam.modeling_jepawam import JepaWamPolicy

    data, cache, record = write_dataset(tmp_path / "data"), tmp_path / "cache", tmp_path / "decodes.txt"
    flags = [*(f"--policy.{k}={v}" for k, v in tiny_overrides(backbones).items()), "--policy.type=jepa_wam",
             f"--policy.camera_keys={json.dumps(CAMERAS)}", "--policy.device=cpu", f"--policy.feature_cache={cache}",
             f"--dataset.repo_id={TOY_REPO}", f"--dataset.root={data}"]
    env = os.environ | {"PYTHONPATH": os.pathsep.join(filter(None, [str(SUPPORT / "record_decodes"),
                                                                     os.environ.get("PYTHONPATH")])),
                        "RECORD_DECODES": str(record), "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}

    def run(command: list[str]) -> list[str]:
        record.write_text("")
        done = subprocess.run(command, env=env, capture_output=True, text=True)
        assert done.returncode == 0, done.stderr[-6000:]
        return record.read_text().splitlines()

    built = run([str(BIN / "jepawam-cache"), *flags, f"--cache_dir={cache}", "--batch_size=8", "--num_workers=1"])
    assert len(built) >= 24 * len(CAMERAS) * 2 and {line.split()[0] for line in built} == {"worker"}  # t, t+δ
    out = tmp_path / "train"
    trained = run([str(BIN / "lerobot-train"), *flags, "--policy.push_to_hub=false", "--batch_size=2",
                   "--num_workers=1", "--steps=2", "--save_freq=2", "--wandb.enable=false", f"--output_dir={out}"])
    assert trained == []

    checkpoint = out / "checkpoints" / "last" / "pretrained_model"
    saved = json.loads((checkpoint / "config.json").read_text())
    assert set(CAMERAS) <= saved["input_features"].keys()
    policy = JepaWamPolicy.from_pretrained(checkpoint).eval()
    pre = PolicyProcessorPipeline.from_pretrained(checkpoint, config_filename="policy_preprocessor.json")
    obs = observation(make_batch(batch_size=1, with_future=False)) | {"task": [TASKS[0]]}
    action = policy.select_action(pre(dict(obs)))
    assert action.shape == (1, 4) and torch.isfinite(action).all()
    with pytest.raises(KeyError, match=CAMERAS[1]):  # it acts on the camera frames
        policy.reset()
        policy.select_action(pre({k: v for k, v in obs.items() if k != CAMERAS[1]}))
