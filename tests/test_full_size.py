"""The paper's full-size model, built on the `meta` device (shapes only, no memory, no download)."""

import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.utils.constants import ACTION, OBS_STATE
from transformers import AutoTokenizer, Qwen2Config, Qwen2Model

from lerobot_policy_jepawam.models.action_expert import FlowMatchingActionExpert
from lerobot_policy_jepawam.models.predictor import SharedPredictor
from lerobot_policy_jepawam.models.representation import encode_current
from lerobot_policy_jepawam.models.transition_head import TransitionHead
from lerobot_policy_jepawam.models.vjepa import build_encoder
from lerobot_policy_jepawam.policies.jepa_wam.configuration_jepawam import JepaWamConfig
from lerobot_policy_jepawam.policies.pi05_jepa.configuration_pi05jepa import PI05JepaConfig
from lerobot_policy_jepawam.policies.pi05_jepa.modeling_pi05jepa import PI05JepaPytorch
from lerobot_policy_jepawam.testing.tiny import QWEN25_05B


def _count(module) -> float:
    return sum(p.numel() for p in module.parameters()) / 1e6


@pytest.fixture(scope="module")
def config():
    return JepaWamConfig(
        vjepa_checkpoint=None, device="cpu",
        input_features={OBS_STATE: PolicyFeature(FeatureType.STATE, (8,))},
        output_features={ACTION: PolicyFeature(FeatureType.ACTION, (7,))},
    )


def test_paper_defaults(config):
    assert (config.chunk_size, config.future_offset, config.transition_loss_weight) == (8, 31, 0.5)
    lora = (config.lora_rank, config.lora_alpha, config.lora_dropout)
    assert (*lora, config.num_action_placeholders) == (32, 64, 0.1, 64)
    assert (config.num_inference_steps, config.action_expert_layers, config.num_future_tokens) == (4, 16, 32)
    assert len(config.camera_keys) == 2 and config.image_size == 384


def test_full_size_parameter_counts(config, backbones):
    with torch.device("meta"):
        encoder = build_encoder(config.vjepa_preset)
        qwen = Qwen2Model(Qwen2Config(**QWEN25_05B))
        assert _count(encoder) == pytest.approx(304.7, rel=0.01)
        assert _count(qwen) == pytest.approx(494.0, rel=0.01)
        predictor = SharedPredictor(config, qwen, AutoTokenizer.from_pretrained(backbones.qwen), visual_dim=1024)
        lora = sum(p.numel() for n, p in predictor.named_parameters() if "lora_" in n) / 1e6
        assert lora == pytest.approx(17.6, rel=0.01)
        assert _count(predictor.projector) == pytest.approx(1.72, rel=0.01)
        head = TransitionHead(896, config.transition_hidden_dim, 1024)
        assert _count(head) == pytest.approx(3.94, rel=0.01)
        expert = FlowMatchingActionExpert(config, condition_dim=896)
        assert _count(expert) == pytest.approx(533.4, rel=0.01)
        # Shapes around the predictor (whose masks need real values): 2 views x 576 tokens, 64 placeholders.
        z = torch.empty(1, 2, 3, 256, 256)
        assert predictor.projector(encode_current(encoder, z)).shape == (1, 1152, 896)
        q_wm, c_t = torch.empty(1, 1152, 896), torch.empty(1, 64, 896)
        assert head(q_wm).shape == (1, 1152, 1024)
        assert expert.sample(c_t, torch.empty(1, 8), noise=torch.empty(1, 8, 7)).shape == (1, 8, 7)


def test_robotwin_preset_and_overrides():
    cfg = JepaWamConfig(preset="robotwin", vjepa_checkpoint=None)
    assert (cfg.chunk_size, cfg.future_offset, cfg.action_prediction, len(cfg.camera_keys)) == (50, 50, "x", 3)
    assert JepaWamConfig(preset="robotwin", chunk_size=30, n_action_steps=10).chunk_size == 30
    assert JepaWamConfig(preset="libero_release").chunk_size == 20
    with pytest.raises(ValueError, match="preset"):
        JepaWamConfig(preset="nope")


def test_pi05_jepa_follows_the_paper_on_the_meta_device():
    config = PI05JepaConfig(device="cpu", input_features={
        "observation.images.image": PolicyFeature(FeatureType.VISUAL, (3, 256, 256)),
        "observation.images.wrist": PolicyFeature(FeatureType.VISUAL, (3, 256, 256)),
        OBS_STATE: PolicyFeature(FeatureType.STATE, (8,))},
        output_features={ACTION: PolicyFeature(FeatureType.ACTION, (7,))})
    config.validate_features()
    assert (config.future_offset, config.wm_loss_weight, config.wm_warmup_steps) == (31, 0.1, 1000)
    assert config.target_cameras == ["observation.images.image"]  # the primary camera only, as the authors
    assert config.tokenizer_name == "google/paligemma-3b-pt-224"
    with torch.device("meta"):
        model = PI05JepaPytorch(config)
        prediction = model.spatial_head(torch.empty(2, 64, 2048))
    assert model.future_tokens.shape == (64, 2048)
    assert model.spatial_head.fc1.weight.shape == (2048, 2048) and model.spatial_head.fc2.weight.shape == (1408, 2048)
    assert prediction.shape == (2, 24 * 24, 1408)  # ViT-g/16 @384: a 24x24 grid of 1408-d patches
