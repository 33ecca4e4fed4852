"""Fixtures. Tiny JEPA-WAM on the real code path: a tiny Qwen2 directory and a tiny V-JEPA `.pt`, written in the
official formats by `lerobot_policy_jepawam.testing.tiny`, loaded by the same code that loads the real ones. What the
tests share besides fixtures is in `helpers`."""

import os
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from helpers import ACTION_DIM, CAMERAS, IMAGE_SIZE, STATE_DIM, TASKS, tiny_overrides
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.utils.constants import ACTION, OBS_STATE

from lerobot_policy_jepawam.policies.jepa_wam.configuration_jepawam import JepaWamConfig
from lerobot_policy_jepawam.sim.rendering import headless
from lerobot_policy_jepawam.testing.tiny import write_tiny_qwen, write_tiny_vjepa

os.environ.setdefault("HF_HUB_OFFLINE", "1")
# Tests render LeRobot's stock MetaWorld env too, which chooses no GL backend: without this, one passed only after
# another in the same worker had imported a module of ours that chooses EGL.
headless()
# torch.compile's kernels go to a cache of this checkout: a process killed while writing one into the machine-wide
# /tmp/torchinductor_<user> leaves a truncated kernel there that fails every later run ("file too short").
os.environ.setdefault("TORCHINDUCTOR_CACHE_DIR", str(Path(__file__).parents[1] / ".pytest_cache" / "torchinductor"))
# pytest-xdist's workers (README's `-n 2`) share the cores, and so do the CLIs they start, which inherit
# OMP_NUM_THREADS: oversubscribed OpenMP threads spin and slow every process on the machine several-fold.
CORES = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1  # Linux: cpuset
THREADS = max(1, min(2, CORES // int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))))
torch.set_num_threads(THREADS)
os.environ["OMP_NUM_THREADS"] = str(THREADS)


@pytest.fixture(scope="session")
def backbones(tmp_path_factory) -> SimpleNamespace:
    root = tmp_path_factory.mktemp("backbones")
    return SimpleNamespace(qwen=write_tiny_qwen(root / "qwen", corpus=TASKS),
                           vjepa=write_tiny_vjepa(root / "vjepa2_1_tiny.pt"))


@pytest.fixture
def make_config(backbones):
    def make(**overrides) -> JepaWamConfig:
        kwargs = tiny_overrides(backbones) | dict(
            camera_keys=list(CAMERAS), device="cpu", push_to_hub=False,
            input_features={
                **{cam: PolicyFeature(FeatureType.VISUAL, (3, IMAGE_SIZE, IMAGE_SIZE)) for cam in CAMERAS},
                OBS_STATE: PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
            },
            output_features={ACTION: PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
        )
        return JepaWamConfig(**(kwargs | overrides))

    return make
