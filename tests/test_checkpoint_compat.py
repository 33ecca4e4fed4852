"""A checkpoint saved by an earlier release of the package loads and acts as it did when it was saved.

`artifacts/checkpoint_v0_1/` was written by `artifacts/make_checkpoint_v0_1.py` with the package's 0.1.0 module
layout; the processors are loaded as `lerobot-eval` loads them, from their saved pipelines."""

from pathlib import Path

import torch
from helpers import make_batch, observation
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.factory import get_policy_class, make_pre_post_processors
from safetensors.torch import load_file

ARTIFACTS = Path(__file__).parent / "artifacts"


def test_checkpoint_saved_before_the_package_was_relaid_loads_and_acts_the_same():
    directory = ARTIFACTS / "checkpoint_v0_1"
    config = PreTrainedConfig.from_pretrained(directory)
    config.device = "cpu"
    policy = get_policy_class(config.type).from_pretrained(directory, config=config).eval()
    pre, post = make_pre_post_processors(config, pretrained_path=str(directory))
    expected = load_file(ARTIFACTS / "checkpoint_v0_1_expected.safetensors")

    obs = observation(make_batch(batch_size=1, seed=3, with_future=False))
    chunk = post(policy.predict_action_chunk(pre(obs), noise=expected["noise"]))
    torch.testing.assert_close(chunk, expected["action_chunk"], rtol=1e-5, atol=1e-6)
