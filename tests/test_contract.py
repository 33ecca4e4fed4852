"""LeRobot's generic policy contract (lerobot/tests/policies/test_policies.py), held for jepa_wam:
the factory resolves it by type, a dataset batch runs through processors and forward unmutated,
save/load is bit-exact, processors round-trip, and a stored reference catches numerical drift."""

import copy
import inspect
import logging
import os
from pathlib import Path

import pytest
import torch
from helpers import make_batch, observation, tiny_overrides, write_dataset
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import get_policy_class, make_policy, make_policy_config, make_pre_post_processors
from lerobot.processor import PolicyProcessorPipeline
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
from lerobot.utils.constants import ACTION
from safetensors.torch import load_file, save_file

from lerobot_policy_jepawam.policies.jepa_wam.configuration_jepawam import JepaWamConfig
from lerobot_policy_jepawam.policies.jepa_wam.modeling_jepawam import JepaWamPolicy

REFERENCE = Path(__file__).parent / "artifacts" / "jepa_wam_tiny_reference.safetensors"


def test_factory_resolves_config_policy_and_processors_by_type(backbones):
    cfg = make_policy_config("jepa_wam", **tiny_overrides(backbones))
    assert isinstance(cfg, JepaWamConfig) and cfg.type == "jepa_wam"
    policy_cls = get_policy_class("jepa_wam")
    assert policy_cls is JepaWamPolicy and policy_cls.name == "jepa_wam"
    assert issubclass(JepaWamConfig, inspect.signature(policy_cls.__init__).parameters["config"].annotation)
    pre, post = make_pre_post_processors(cfg)
    assert pre.name == "policy_preprocessor" and post.name == "policy_postprocessor"


@pytest.fixture
def dataset(tmp_path, backbones):
    root = write_dataset(tmp_path / "data", episodes=2, length=12)
    cfg = make_policy_config("jepa_wam", **tiny_overrides(backbones), device="cpu",
                             camera_keys=["observation.images.front", "observation.images.wrist"])
    meta = LeRobotDataset("local/jepawam_toy", root=root).meta
    ds = LeRobotDataset("local/jepawam_toy", root=root, delta_timestamps=resolve_delta_timestamps(cfg, meta))
    return cfg, ds


def test_dataset_batch_through_processors_and_forward_is_not_mutated(dataset, tmp_path):
    cfg, ds = dataset
    torch.manual_seed(0)
    policy = make_policy(cfg, ds_meta=ds.meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    batch = pre(next(iter(torch.utils.data.DataLoader(ds, batch_size=2, shuffle=False))))
    before = copy.deepcopy(batch)
    loss, logs = policy(batch)
    assert torch.isfinite(loss) and logs["transition_loss"] > 0
    assert batch.keys() == before.keys()
    for key, value in before.items():
        assert torch.equal(batch[key], value) if torch.is_tensor(value) else batch[key] == value

    # Processors, normalisation statistics included, survive save/load.
    pre.save_pretrained(tmp_path / "proc")
    post.save_pretrained(tmp_path / "proc")
    pre2 = PolicyProcessorPipeline.from_pretrained(tmp_path / "proc", config_filename="policy_preprocessor.json")
    post2 = PolicyProcessorPipeline.from_pretrained(
        tmp_path / "proc", config_filename="policy_postprocessor.json",
        to_transition=policy_action_to_transition, to_output=transition_to_policy_action)
    raw = next(iter(torch.utils.data.DataLoader(ds, batch_size=2, shuffle=False)))
    a, b = pre(copy.deepcopy(raw)), pre2(copy.deepcopy(raw))
    for key in a:
        assert torch.equal(a[key], b[key]) if torch.is_tensor(a[key]) else a[key] == b[key]
    action = torch.randn(2, 4)
    assert torch.equal(post(action), post2(action))


def test_delta_longer_than_every_episode_warns_once(dataset, caplog):
    cfg, ds = dataset
    cfg.future_offset = 40  # episodes are 12 frames long
    with caplog.at_level(logging.WARNING):
        make_policy(cfg, ds_meta=ds.meta)
    assert sum("exceeds" in r.getMessage() or "not shorter" in r.getMessage() for r in caplog.records) == 1


def test_checkpoint_with_other_action_dim_fails_naming_the_key(make_config, tmp_path):
    JepaWamPolicy(make_config()).save_pretrained(tmp_path / "ckpt")
    cfg = JepaWamConfig.from_pretrained(tmp_path / "ckpt")
    cfg.output_features = {ACTION: PolicyFeature(FeatureType.ACTION, (7,))}
    with pytest.raises(RuntimeError, match="`action` 7-D"):
        JepaWamPolicy.from_pretrained(tmp_path / "ckpt", config=cfg)


def _reference_outputs(make_config) -> dict[str, torch.Tensor]:
    torch.manual_seed(0)
    policy = JepaWamPolicy(make_config())
    batch = make_batch(seed=0)
    policy.train()
    torch.manual_seed(1)
    loss, logs = policy(batch)
    policy.eval()
    noise = torch.randn(2, 4, 4, generator=torch.Generator().manual_seed(2))
    return {"loss": loss.detach(), "action_loss": torch.tensor(logs["action_loss"]),
            "transition_loss": torch.tensor(logs["transition_loss"]),
            "actions": policy.predict_action_chunk(observation(batch), noise=noise)}


def test_outputs_match_the_stored_reference(make_config):
    """Fails on any unintended numerical change. After an intended one, regenerate with
    JEPAWAM_REGENERATE_REFERENCE=1 pytest tests/test_contract.py -k reference, and say why in the commit."""
    outputs = _reference_outputs(make_config)
    if os.environ.get("JEPAWAM_REGENERATE_REFERENCE") == "1":
        save_file(outputs, REFERENCE)
    reference = load_file(REFERENCE)
    assert reference.keys() == outputs.keys()
    for key, value in reference.items():
        torch.testing.assert_close(outputs[key], value, atol=1e-5, rtol=1e-5, msg=key)
