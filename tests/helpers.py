"""What the tests share: the tiny JEPA-WAM's and the toy pi05_jepa's settings, batches and datasets, statistics
checks, and running LeRobot's CLIs. Fixtures live in `conftest.py`; test modules import this, never each other."""

import contextlib
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import psutil
import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.utils.constants import ACTION, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS, OBS_STATE

from lerobot_policy_jepawam.data import statistics as ds_stats
from lerobot_policy_jepawam.policies.jepa_wam.configuration_jepawam import JepaWamConfig
from lerobot_policy_jepawam.policies.pi05_jepa.configuration_pi05jepa import PI05JepaConfig
from lerobot_policy_jepawam.policies.processor_steps import future_key

CAMERAS = ["observation.images.front", "observation.images.wrist"]
TASKS = ["pick up the red block", "push the block to the green target and then stop"]
STATE_DIM, ACTION_DIM, IMAGE_SIZE = 6, 4, 48
TOY_REPO = "local/jepawam_toy"  # `write_dataset`'s repo_id
BIN = Path(sys.executable).parent
SUPPORT = Path(__file__).parent / "support"


# --- the tiny JEPA-WAM --------------------------------------------------------------------------------------------

def tiny_overrides(backbones) -> dict:
    """CLI-style settings of the tiny model, shared by the in-process and the CLI tests."""
    return dict(
        vjepa_preset="vit_tiny", vjepa_checkpoint=str(backbones.vjepa), qwen_model=str(backbones.qwen),
        lora_rank=4, lora_alpha=8, action_placeholder_token_id=100, transition_hidden_dim=32,
        action_expert_layers=2, action_expert_heads=2, action_expert_head_dim=16, action_expert_hidden_size=32,
        num_future_tokens=4, chunk_size=4, n_action_steps=2, future_offset=3, dtype="float32",
    )


def make_batch(batch_size: int = 2, chunk: int = 4, seed: int = 0, with_future: bool = True) -> dict:
    g = torch.Generator().manual_seed(seed)
    frames = 2 if with_future else 1
    batch = {cam: torch.rand(batch_size, frames, 3, IMAGE_SIZE, IMAGE_SIZE, generator=g) for cam in CAMERAS}
    batch[OBS_STATE] = torch.randn(batch_size, frames, STATE_DIM, generator=g)
    if not with_future:
        batch = {k: v[:, 0] for k, v in batch.items()}
    batch[ACTION] = torch.randn(batch_size, chunk, ACTION_DIM, generator=g)
    batch["action_is_pad"] = torch.zeros(batch_size, chunk, dtype=torch.bool)
    batch["task"] = [TASKS[i % len(TASKS)] for i in range(batch_size)]
    return batch


def observation(batch: dict) -> dict:
    """The current-frame part of a training batch, as the env loop delivers it."""
    obs = {k: (v[:, 0] if v.ndim in (3, 5) else v) for k, v in batch.items() if k.startswith("observation")}
    return obs | {"task": batch["task"]}


def write_dataset(root: Path, episodes: int = 2, length: int = 12, cameras=CAMERAS, image_size: int = IMAGE_SIZE,
                  state_dim: int = STATE_DIM, action_dim: int = ACTION_DIM, repo_id: str = TOY_REPO,
                  video: bool = False) -> Path:
    """A LeRobotDataset v3 of random frames, by default with the tiny policy's features and its cameras stored as
    images in the parquet files (`video`: as videos)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {cam: {"dtype": "video" if video else "image", "shape": (image_size, image_size, 3),
                      "names": ["height", "width", "channels"]} for cam in cameras}
    features["observation.state"] = {"dtype": "float32", "shape": (state_dim,), "names": None}
    features["action"] = {"dtype": "float32", "shape": (action_dim,), "names": None}
    ds = LeRobotDataset.create(repo_id, fps=10, features=features, root=root, use_videos=video,
                               **({"video_backend": "pyav"} if video else {}))
    rng = np.random.default_rng(0)
    for ep in range(episodes):
        for _ in range(length):
            frame = {cam: rng.integers(0, 255, (image_size, image_size, 3), dtype=np.uint8) for cam in cameras}
            frame["observation.state"] = rng.standard_normal(state_dim).astype(np.float32)
            frame["action"] = rng.uniform(-1, 1, action_dim).astype(np.float32)
            ds.add_frame(frame | {"task": TASKS[ep % 2]})
        ds.save_episode()
    ds.finalize()
    return root


def assert_render_close(ours: np.ndarray, theirs: np.ndarray, name: str) -> None:
    """Headless MuJoCo renders through a software rasteriser whose rounding follows the CPU's vector unit: on a CPU
    other than a fixture's a few pixels differ by one level (8 of LIBERO's 4096 on an AVX2 EPYC against AVX-512)."""
    diff = np.abs(ours.astype(int) - theirs.astype(int))
    differing = (diff > 0).any(-1)
    assert diff.max() <= 1 and differing.mean() < 0.01, (
        f"`{name}`: {differing.sum()} of {differing.size} pixels differ from the fixture, by up to {diff.max()} levels")


# --- the tiny policy on a `write_dataset` dataset, as lerobot-train and jepawam-cache build it ----------------------

def dataset_config(backbones, **overrides) -> JepaWamConfig:
    """The tiny policy's settings without features: `make_policy` takes those from the dataset."""
    return JepaWamConfig(**tiny_overrides(backbones) | dict(camera_keys=list(CAMERAS), device="cpu") | overrides)


def dataset_policy(config, data):
    """(policy, preprocessor, dataset metadata) of `config` on the dataset at `data`."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    meta = LeRobotDataset(TOY_REPO, root=data).meta
    torch.manual_seed(0)
    policy = make_policy(config, ds_meta=meta)
    pre, _ = make_pre_post_processors(config, dataset_stats=meta.stats)
    return policy, pre, meta


def build_cache(cache_dir, policy, pre, meta, data, dtype="float16", shard_size=8, frames=None):
    """The feature cache of `policy`'s encoder over the dataset at `data`, as `jepawam-cache` builds it."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_policy_jepawam.cli.cache import frame_batches
    from lerobot_policy_jepawam.data.feature_cache import build, describe

    config = policy.config
    plan = config.cache_plan()
    dataset = LeRobotDataset(TOY_REPO, root=data, delta_timestamps=plan.delta_timestamps(meta), return_uint8=True)
    frames = frames or frame_batches(dataset, pre, plan, batch_size=4, num_workers=0)
    description = describe(policy.model.encoder, config.camera_keys, config.future_offset, ("current", "target"),
                           meta)
    return build(cache_dir, description, policy.model.encoder, frames, shard_size=shard_size, dtype=dtype,
                 show_progress=False)


def training_batch(config, meta, data, indices):
    """The dataset's items at `indices`, collated, with the delta timestamps lerobot-train asks for."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset(TOY_REPO, root=data, delta_timestamps=resolve_delta_timestamps(config, meta))
    return torch.utils.data.default_collate([dataset[i] for i in indices])


# --- the toy pi05_jepa (LeRobot's pi05 at `tiny.tiny_pi05` size; language tokens fed directly) ---------------------

PI05_IMAGE_SIZE, PI05_TOKENS, PI05_CHUNK, PI05_FUTURE = 32, 8, 4, 4
PI05_SHARED = dict(device="cpu", push_to_hub=False, chunk_size=PI05_CHUNK, n_action_steps=2,
                   tokenizer_max_length=PI05_TOKENS, image_resolution=(PI05_IMAGE_SIZE, PI05_IMAGE_SIZE))


def pi05_features() -> dict:
    return dict(
        input_features={**{cam: PolicyFeature(FeatureType.VISUAL, (3, PI05_IMAGE_SIZE, PI05_IMAGE_SIZE))
                           for cam in CAMERAS},
                        OBS_STATE: PolicyFeature(FeatureType.STATE, (STATE_DIM,))},
        output_features={ACTION: PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
    )


def jepa_config(**overrides) -> PI05JepaConfig:
    tiny = dict(num_future_tokens=PI05_FUTURE, vjepa_teacher_preset="vit_tiny", wm_warmup_steps=10)
    return PI05JepaConfig(**pi05_features(), **(PI05_SHARED | tiny | overrides))


def pi05_batch(batch_size: int = 2, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    batch = {cam: torch.rand(batch_size, 3, PI05_IMAGE_SIZE, PI05_IMAGE_SIZE, generator=g) for cam in CAMERAS}
    batch[future_key(CAMERAS[0])] = torch.rand(batch_size, 3, PI05_IMAGE_SIZE, PI05_IMAGE_SIZE, generator=g)
    batch[OBS_STATE] = torch.randn(batch_size, STATE_DIM, generator=g)
    batch[OBS_LANGUAGE_TOKENS] = torch.randint(0, 500, (batch_size, PI05_TOKENS), generator=g)
    mask = torch.ones(batch_size, PI05_TOKENS, dtype=torch.bool)
    mask[0, 5:] = False  # right padding, as the tokenizer step writes it
    batch[OBS_LANGUAGE_ATTENTION_MASK] = mask
    batch[ACTION] = torch.randn(batch_size, PI05_CHUNK, ACTION_DIM, generator=g)
    return batch


# --- normalisation statistics ---------------------------------------------------------------------------------------

def all_frames(root: Path) -> dict[str, np.ndarray]:
    import pandas as pd

    table = pd.concat(pd.read_parquet(p) for p in sorted((root / "data").rglob("*.parquet")))
    return {k: np.stack(table[k].to_numpy()) for k in (OBS_STATE, ACTION)}


def assert_global_quantiles(stats: dict, root: Path) -> None:
    """`stats` (numpy or tensors) hold np.quantile over all of `root`'s frames for state and action."""
    for key, x in all_frames(root).items():
        for name, level in ds_stats.QUANTILES.items():
            np.testing.assert_allclose(np.asarray(stats[key][name]), np.quantile(x, level, axis=0), rtol=1e-5,
                                       atol=1e-6, err_msg=f"{key} {name}")


def saved_normaliser_stats(ckpt: Path) -> dict:
    """The preprocessor's normaliser stats as a checkpoint directory holds them."""
    from lerobot.processor import NormalizerProcessorStep, PolicyProcessorPipeline

    pre = PolicyProcessorPipeline.from_pretrained(ckpt, config_filename="policy_preprocessor.json")
    step = next(s for s in pre.steps if isinstance(s, NormalizerProcessorStep))
    stats: dict = {}
    for name, value in step.state_dict().items():
        key, stat = name.rsplit(".", 1)
        stats.setdefault(key, {})[stat] = value.numpy()
    return stats


# --- LeRobot's CLIs -------------------------------------------------------------------------------------------------

def _policy_flags(backbones) -> list[str]:
    flags = [f"--policy.{k}={v}" for k, v in tiny_overrides(backbones).items()]
    return flags + [f"--policy.camera_keys={json.dumps(CAMERAS)}", "--policy.device=cpu", "--policy.push_to_hub=false"]


def _run(cmd: list[str], cwd: Path, timeout: int = 600, on_failure=lambda: "") -> str:
    pythonpath = os.pathsep.join(filter(None, [str(SUPPORT), os.environ.get("PYTHONPATH")]))
    env = os.environ | {"PYTHONPATH": pythonpath, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled",
                        "GLOO_SOCKET_IFNAME": "lo"}
    # Output goes to files, not pipes: a rank that outlives a kill would otherwise hold the pipe open forever.
    out, err = cwd / f"{Path(cmd[0]).name}.stdout", cwd / f"{Path(cmd[0]).name}.stderr"
    with out.open("w") as stdout, err.open("w") as stderr:
        proc = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=stdout, stderr=stderr, text=True)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            # torchrun starts each rank in a session of its own, so the whole tree is killed, not a group.
            tree = psutil.Process(proc.pid)
            alive = tree.children(recursive=True)
            ranks = sorted(_rank_of(p) for p in alive)
            for p in [*alive, tree]:
                with contextlib.suppress(psutil.NoSuchProcess):
                    p.kill()
            proc.wait()
            pytest.fail(f"timed out after {timeout}s (ranks still running: {ranks}): {' '.join(cmd)}\n"
                        f"{on_failure()}\n{out.read_text()[-3000:]}\n{err.read_text()[-5000:]}")
    stdout, stderr = out.read_text(), err.read_text()
    assert proc.returncode == 0, (f"{' '.join(cmd)}\n{on_failure()}\n--- stdout\n{stdout[-4000:]}\n"
                                  f"--- stderr\n{stderr[-6000:]}")
    return stdout + stderr


def _rank_of(process: psutil.Process) -> str:
    with contextlib.suppress(psutil.Error):
        return process.environ().get("RANK", f"pid {process.pid}")
    return f"pid {process.pid}"


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]
