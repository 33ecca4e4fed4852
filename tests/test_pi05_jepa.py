"""pi05_jepa against LeRobot's own pi05, both built at toy size by `tiny.tiny_pi05` (CPU, seconds).

Language tokens are fed directly (the PaliGemma tokenizer is gated); the CLI test writes a tiny one."""

import json
import logging
import re
import shutil
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from helpers import (
    ACTION_DIM,
    BIN,
    CAMERAS,
    PI05_CHUNK,
    PI05_FUTURE,
    PI05_IMAGE_SIZE,
    PI05_SHARED,
    PI05_TOKENS,
    STATE_DIM,
    _run,
    assert_global_quantiles,
    jepa_config,
    pi05_batch,
    pi05_features,
    saved_normaliser_stats,
    write_dataset,
)
from lerobot.policies.factory import make_pre_post_processors
from lerobot.policies.pi05.configuration_pi05 import PI05Config
from lerobot.policies.pi05.modeling_pi05 import PI05Policy
from lerobot.utils.constants import ACTION, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS, OBS_STATE
from safetensors.torch import load_file, save_file

from lerobot_policy_jepawam.policies.pi05_jepa.modeling_pi05jepa import (
    NEW_KEY_PREFIXES,
    PI05JepaPolicy,
    SpatialTargetHead,
)
from lerobot_policy_jepawam.policies.pi05_jepa.processor_pi05jepa import (
    make_pi05_jepa_pre_post_processors,
    write_pi05_jepa_processors,
)
from lerobot_policy_jepawam.policies.processor_steps import future_key
from lerobot_policy_jepawam.testing.tiny import tiny_pi05, write_tiny_paligemma_tokenizer, write_tiny_vjepa


def new_key(key: str) -> bool:
    return key.startswith(NEW_KEY_PREFIXES)


@pytest.fixture(scope="module", autouse=True)
def tiny_backbones():
    """Every pi05 and pi05_jepa of this module is built at toy size."""
    with tiny_pi05():
        yield


@pytest.fixture(scope="module")
def policies() -> tuple[PI05Policy, PI05JepaPolicy]:
    """A tiny pi05 and a tiny pi05_jepa holding the same pi05 weights."""
    torch.manual_seed(0)
    jepa = PI05JepaPolicy(jepa_config())
    pi05 = PI05Policy(PI05Config(**PI05_SHARED, **pi05_features()))
    pi05.load_state_dict({k: v for k, v in jepa.state_dict().items() if not new_key(k)}, strict=True)
    return pi05, jepa


def model_inputs(policy, batch):
    images, img_masks = policy._preprocess_images(batch)
    return images, img_masks, batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK]


# --- pi05_jepa acts exactly as pi05 ------------------------------------------------------------------------


def test_select_action_equals_pi05(policies):
    pi05, jepa = policies
    batch = pi05_batch()
    observation = {k: v for k, v in batch.items() if k != ACTION and not k.endswith(".future")}
    actions = []
    for policy in (pi05, jepa):
        policy.reset()
        torch.manual_seed(1)  # the denoising noise
        actions.append(policy.select_action(observation))
    assert actions[0].shape == (2, ACTION_DIM)
    assert (actions[0] - actions[1]).abs().max() <= 1e-5


def test_training_action_loss_equals_pi05(policies):
    pi05, jepa = policies
    batch = pi05_batch(seed=1)
    actions = pi05.prepare_action(batch)
    noise, time = torch.randn_like(actions), torch.tensor([0.3, 0.9])
    with torch.no_grad():
        expected = pi05.model.forward(*model_inputs(pi05, batch), actions, noise, time)
        got, prediction = jepa.model.forward(*model_inputs(jepa, batch), actions, noise, time)
    assert (expected - got).abs().max() <= 1e-5
    assert prediction.shape == (2, 4 * 4, 64)  # vit_tiny: a 4x4 grid of 64-d patches, one target camera

    # The policy-level loss draws noise and time as pi05 does; its action part is pi05's loss.
    with torch.no_grad():
        torch.manual_seed(2)
        pi05_loss, _ = pi05.forward(batch)
        torch.manual_seed(2)
        _, logs = jepa.forward(batch)
    assert abs(pi05_loss.item() - logs["action_loss"]) <= 1e-5


def test_wm_gradient_reaches_the_vlm_and_not_the_action_expert(policies):
    _, jepa = policies
    batch = pi05_batch(seed=2)
    actions = jepa.prepare_action(batch)
    jepa.zero_grad(set_to_none=True)
    _, prediction = jepa.model.forward(*model_inputs(jepa, batch), actions, torch.randn_like(actions),
                                       torch.tensor([0.5, 0.5]))
    target = jepa.world_model_target(batch)
    (1 - torch.cosine_similarity(prediction, target, dim=-1)).mean().backward()
    model = jepa.model
    vlm = model.paligemma_with_expert.paligemma.model
    for name, module in [("language model", vlm.language_model), ("vision tower", vlm.vision_tower),
                         ("future tokens", model), ("spatial head", model.spatial_head)]:
        params = [model.future_tokens] if name == "future tokens" else list(module.parameters())
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in params), name
    expert_side = [*model.paligemma_with_expert.gemma_expert.parameters(), *model.action_in_proj.parameters(),
                   *model.action_out_proj.parameters(), *model.time_mlp_in.parameters(),
                   *model.time_mlp_out.parameters()]
    assert all(p.grad is None or p.grad.abs().max() == 0 for p in expert_side)
    jepa.zero_grad(set_to_none=True)


# --- sizes and the spatial read-out ------------------------------------------------------------------------


def test_spatial_head_lays_out_patches_and_cameras_as_the_target():
    """With the MLP made the identity, target patch (3i+1, 3j+1) of camera v is future token (i, j)'s v-th slice:
    row-major patches, cameras one after the other, as `representation.joint_target` orders them."""
    dim, cameras = 5, 2
    head = SpatialTargetHead(cameras * dim, dim, cameras, grid=8, target_grid=24)
    head.norm = head.fc1 = head.act = head.fc2 = torch.nn.Identity()
    tokens = torch.randn(1, 64, cameras * dim)
    out = head(tokens)
    for v in range(cameras):
        for i, j in [(0, 0), (2, 5), (7, 7)]:
            patch = v * 24 * 24 + (3 * i + 1) * 24 + (3 * j + 1)
            assert torch.allclose(out[0, patch], tokens[0, i * 8 + j, v * dim:(v + 1) * dim], atol=1e-6)


# --- attention masks and positions, token by token ---------------------------------------------------------


def test_future_tokens_attention_and_positions_token_by_token(policies):
    _, jepa = policies
    batch = pi05_batch()
    with torch.no_grad():
        prefix_pad, prefix_att = jepa.model.embed_prefix(*model_inputs(jepa, batch))[1:]
        actions = jepa.prepare_action(batch)
        suffix_pad, suffix_att = jepa.model.embed_suffix(actions, torch.tensor([0.5, 0.5]))[1:3]
    att, positions = jepa.model.attention_layout(prefix_pad, prefix_att, suffix_pad, suffix_att)
    n_prefix = prefix_pad.shape[1]
    n_images = n_prefix - PI05_TOKENS
    future = range(n_prefix, n_prefix + PI05_FUTURE)
    suffix = range(n_prefix + PI05_FUTURE, n_prefix + PI05_FUTURE + PI05_CHUNK)
    for b in range(2):
        valid_prefix = [k for k in range(n_prefix) if prefix_pad[b, k]]
        assert len(valid_prefix) == n_images + (5 if b == 0 else PI05_TOKENS)
        for q in valid_prefix:  # image and language rows
            assert all(att[b, q, k] for k in valid_prefix)
            assert not any(att[b, q, k] for k in [*future, *suffix])
        for q in future:
            assert all(att[b, q, k] == bool(prefix_pad[b, k]) for k in range(n_prefix))
            assert all(att[b, q, k] for k in future)
            assert not any(att[b, q, k] for k in suffix)
        for q in suffix:
            assert all(att[b, q, k] == bool(prefix_pad[b, k]) for k in range(n_prefix))
            assert not any(att[b, q, k] for k in future)
            assert all(att[b, q, k] for k in suffix)

    # Without the future rows and columns, mask and positions are plain pi05's (`PI05Pytorch.forward`).
    pad = torch.cat([prefix_pad, suffix_pad], dim=1)
    from lerobot.policies.common.vla_utils import make_att_2d_masks

    pi05_att = make_att_2d_masks(pad, torch.cat([prefix_att, suffix_att], dim=1))
    keep = [*range(n_prefix), *suffix]
    assert torch.equal(att[:, keep][:, :, keep], pi05_att)
    assert torch.equal(positions[:, keep], torch.cumsum(pad, dim=1) - 1)
    n_valid = prefix_pad.sum(1, keepdim=True)
    assert torch.equal(positions[:, list(suffix)], n_valid + torch.arange(PI05_CHUNK))  # as `denoise_step` offsets them


def test_inference_runs_neither_future_tokens_nor_head_nor_teacher():
    torch.manual_seed(0)
    policy = PI05JepaPolicy(jepa_config())
    calls = []
    policy.model.spatial_head.register_forward_hook(lambda *_: calls.append("head"))
    batch = pi05_batch()
    policy.select_action({k: v for k, v in batch.items() if k != ACTION})
    assert calls == [] and policy._teacher == ()
    policy.train()
    policy.forward(batch)
    assert calls == ["head"] and len(policy._teacher) == 1


def test_an_offset_longer_than_every_episode_is_warned_about(caplog, tmp_path):
    # A dataset's metadata without its data files: the policy keeps the stored statistics and says so.
    episodes = SimpleNamespace(episodes={"length": [12, 20]}, root=tmp_path, features={}, stats={})
    with caplog.at_level(logging.WARNING):
        PI05JepaPolicy(jepa_config(future_offset=20), dataset_meta=episodes)
    assert "`future_offset` δ=20 is not shorter than any episode" in caplog.text


def test_peft_is_refused_because_lora_on_the_expert_would_leave_l_wm_idle(policies):
    _, jepa = policies
    with pytest.raises(ValueError, match="does not support `--peft"):
        jepa._validate_peft_config(None)


# --- λ warmup, checkpoints, strict loading ----------------------------------------------------------------


def test_wm_weight_warms_up_linearly_across_save_and_resume(tmp_path):
    policy = PI05JepaPolicy(jepa_config(wm_loss_weight=0.1, wm_warmup_steps=10))
    assert policy.wm_weight() == 0.0
    for _ in range(4):
        policy.update()
    assert policy.wm_weight() == pytest.approx(0.04)
    batch = pi05_batch()
    loss, logs = policy.forward(batch)
    assert logs["wm_weight"] == pytest.approx(0.04) and logs["wm_loss"] > 0
    assert loss.item() == pytest.approx(logs["action_loss"] + 0.04 * logs["wm_loss"], rel=1e-5)

    policy.save_pretrained(tmp_path / "ckpt")
    resumed = PI05JepaPolicy.from_pretrained(tmp_path / "ckpt")
    assert int(resumed.train_step) == 4 and resumed.wm_weight() == pytest.approx(0.04)
    for _ in range(6):
        resumed.update()
    assert resumed.wm_weight() == pytest.approx(0.1)
    resumed.update()
    assert resumed.wm_weight() == pytest.approx(0.1)


def test_a_checkpoint_saved_with_tiny_backbones_false_still_loads(tmp_path):
    """0.1.0 wrote its test hook `tiny_backbones` into every config.json: it is read past and never written again."""
    torch.manual_seed(0)
    policy = PI05JepaPolicy(jepa_config())
    policy.save_pretrained(tmp_path / "old")
    config_file = tmp_path / "old" / "config.json"
    saved = json.loads(config_file.read_text())
    assert "tiny_backbones" not in saved
    config_file.write_text(json.dumps(saved | {"tiny_backbones": False}))
    loaded = PI05JepaPolicy.from_pretrained(tmp_path / "old")
    assert loaded.config.num_future_tokens == PI05_FUTURE
    assert all(torch.equal(v, loaded.state_dict()[k]) for k, v in policy.state_dict().items())
    loaded.save_pretrained(tmp_path / "new")
    assert json.loads((tmp_path / "new" / "config.json").read_text()) == saved


def test_teacher_is_absent_from_the_saved_checkpoint(tmp_path, policies):
    _, jepa = policies
    jepa.forward(pi05_batch())  # builds the teacher
    teacher_keys = set(jepa._teacher[0].state_dict())
    jepa.save_pretrained(tmp_path)
    saved = set(load_file(tmp_path / "model.safetensors"))
    assert saved == set(jepa.state_dict())
    assert not [k for k in saved if any(k == t or k.endswith("." + t) for t in teacher_keys)]
    assert any(k.startswith("model.spatial_head.") for k in saved)  # kept to resume training


@pytest.fixture(scope="module")
def pi05_checkpoint(tmp_path_factory, policies) -> Path:
    pi05, _ = policies
    directory = tmp_path_factory.mktemp("pi05_ckpt")
    pi05.save_pretrained(directory)
    return directory


def test_pi05_checkpoint_loads_every_pi05_weight_and_initialises_only_new_ones(pi05_checkpoint, policies):
    pi05, _ = policies
    torch.manual_seed(5)
    policy = PI05JepaPolicy.from_pretrained(pi05_checkpoint, config=jepa_config())
    state, reference = policy.state_dict(), pi05.state_dict()
    assert all(torch.equal(state[k], v) for k, v in reference.items())
    new = sorted(k for k in state if k not in reference)
    assert new and all(new_key(k) for k in new)
    assert int(policy.train_step) == 0
    assert 0.01 < policy.model.future_tokens.std().item() < 0.03  # fresh N(0, 0.02²)


@pytest.mark.parametrize("change", ["extra", "missing", "partial_new", "resized"])
def test_a_checkpoint_with_other_keys_or_sizes_fails_naming_them(tmp_path, pi05_checkpoint, policies, change):
    _, jepa = policies
    state = load_file(pi05_checkpoint / "model.safetensors")
    if change == "extra":
        state["model.extra_head.weight"], name = torch.zeros(2), "model.extra_head.weight"
    elif change == "missing":
        name = "model.action_in_proj.weight"
        del state[name]
    elif change == "partial_new":  # a pi05_jepa checkpoint lacking one of its own keys
        state = dict(jepa.state_dict())
        name = "model.spatial_head.fc2.weight"
        del state[name]
    else:  # trained with another max_action_dim
        name = "model.action_in_proj.weight"
        state[name] = state[name][:, :16]
    (tmp_path / "ckpt").mkdir()
    save_file({k: v.contiguous() for k, v in state.items()}, tmp_path / "ckpt" / "model.safetensors")
    (tmp_path / "ckpt" / "config.json").write_text((pi05_checkpoint / "config.json").read_text())
    with pytest.raises(ValueError, match=re.escape(name)):
        PI05JepaPolicy.from_pretrained(tmp_path / "ckpt", config=jepa_config())


# --- processors ----------------------------------------------------------------------------------------------


def test_processor_hands_pi05_frame_t_and_keeps_t_plus_delta_aside(tmp_path):
    tokenizer = write_tiny_paligemma_tokenizer(tmp_path / "tok", corpus=["pick up the block"])
    config = jepa_config(tokenizer_name=str(tokenizer), tokenizer_max_length=64)
    stats = {OBS_STATE: {"q01": -torch.ones(STATE_DIM), "q99": torch.ones(STATE_DIM)},
             ACTION: {"q01": -torch.ones(ACTION_DIM), "q99": torch.ones(ACTION_DIM)}}
    pre, _ = make_pi05_jepa_pre_post_processors(config, dataset_stats=stats)
    sample = _two_frame_sample()
    out = pre(dict(sample))
    frame_t = pre({**{k: v[:, 0] for k, v in sample.items() if k.startswith("observation")},
                   ACTION: sample[ACTION], "task": sample["task"]})
    assert torch.equal(out[OBS_LANGUAGE_TOKENS], frame_t[OBS_LANGUAGE_TOKENS])
    assert torch.equal(out[CAMERAS[0]], sample[CAMERAS[0]][:, 0]) and out[OBS_STATE].shape == (2, STATE_DIM)
    assert torch.equal(out[future_key(CAMERAS[0])], sample[CAMERAS[0]][:, 1])
    assert future_key(CAMERAS[1]) not in out  # only the target camera (the first, by default)
    assert future_key(CAMERAS[0]) not in frame_t  # at deployment there is no t+δ frame


def test_a_processor_saved_under_the_split_steps_0_1_name_still_splits(tmp_path):
    from lerobot.lerobot_types import TransitionKey
    from lerobot.processor import PolicyProcessorPipeline

    from lerobot_policy_jepawam.policies.processor_steps import SplitFutureFramesStep

    tokenizer = write_tiny_paligemma_tokenizer(tmp_path / "tokenizer", corpus=["pick up the block"])
    pre, _ = make_pi05_jepa_pre_post_processors(jepa_config(tokenizer_name=str(tokenizer), tokenizer_max_length=64))
    pre.save_pretrained(tmp_path / "saved")
    saved = tmp_path / "saved" / "policy_preprocessor.json"
    text = saved.read_text()
    assert '"jepawam_split_future_frames"' in text
    saved.write_text(text.replace('"jepawam_split_future_frames"', '"pi05_jepa_split_future_frame"'))
    reloaded = PolicyProcessorPipeline.from_pretrained(tmp_path / "saved", "policy_preprocessor.json")
    [split] = [step for step in reloaded.steps if isinstance(step, SplitFutureFramesStep)]
    sample = _two_frame_sample()
    out = split({TransitionKey.OBSERVATION: {k: v for k, v in sample.items() if k.startswith("observation")}})
    assert torch.equal(out[TransitionKey.OBSERVATION][future_key(CAMERAS[0])], sample[CAMERAS[0]][:, 1])


def _two_frame_sample(seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    sample = {cam: torch.rand(2, 2, 3, PI05_IMAGE_SIZE, PI05_IMAGE_SIZE, generator=g) for cam in CAMERAS}
    sample[OBS_STATE] = torch.rand(2, 2, STATE_DIM, generator=g) * 2 - 1
    sample[ACTION] = torch.zeros(2, PI05_CHUNK, ACTION_DIM)
    sample["task"] = ["pick up the block", "pick up the block"]
    return sample


def test_fine_tuning_from_a_local_pi05_copy_gets_the_pi05_jepa_processors(tmp_path, pi05_checkpoint):
    """What lerobot-train does with `--policy.type=pi05_jepa --policy.pretrained_path=<pi05 copy>`: weights and
    processors both come from that directory, the stats from the dataset."""
    base = Path(shutil.copytree(pi05_checkpoint, tmp_path / "pi05_base"))
    tokenizer = write_tiny_paligemma_tokenizer(tmp_path / "tok", corpus=["pick up the block"])
    config = jepa_config(tokenizer_name=str(tokenizer), tokenizer_max_length=64, pretrained_path=str(base))
    write_pi05_jepa_processors(base, config)
    policy = PI05JepaPolicy.from_pretrained(base, config=config)
    stats = {OBS_STATE: {"q01": -torch.ones(STATE_DIM), "q99": torch.ones(STATE_DIM)},
             ACTION: {"q01": -torch.ones(ACTION_DIM), "q99": torch.ones(ACTION_DIM)}}
    features = {**config.input_features, **config.output_features}
    pre, _ = make_pre_post_processors(config, pretrained_path=str(base), preprocessor_overrides={
        "device_processor": {"device": "cpu"}, "rename_observations_processor": {"rename_map": {}},
        "normalizer_processor": {"features": features, "norm_map": config.normalization_mapping, "stats": stats}})
    batch = pre(_two_frame_sample())
    assert all(future_key(cam) in batch for cam in CAMERAS) and batch[OBS_STATE].shape == (2, STATE_DIM)
    _, logs = policy.train().forward(batch)
    assert logs["wm_loss"] > 0


def test_a_batch_that_skipped_the_pi05_jepa_processor_fails_clearly(policies):
    _, jepa = policies
    batch = pi05_batch()
    with pytest.raises(KeyError, match=re.escape(future_key(CAMERAS[0]))):
        jepa.forward({k: v for k, v in batch.items() if not k.endswith(".future")})
    stacked = {**batch, CAMERAS[0]: torch.stack([batch[CAMERAS[0]]] * 2, 1)}
    with pytest.raises(ValueError, match="pi05_jepa preprocessor"):
        jepa.forward(stacked)


# --- LeRobot's CLIs ------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_lerobot_train_then_lerobot_eval(tmp_path):
    data = write_dataset(tmp_path / "data", episodes=2, length=8)
    tokenizer = write_tiny_paligemma_tokenizer(tmp_path / "tok", corpus=["reach", "pick up the red block"])
    teacher = write_tiny_vjepa(tmp_path / "vjepa_tiny.pt", preset="vit_tiny")
    # pi05 at toy size in both CLIs (tests/support/tiny_pi05_backbones): LeRobot imports any --*.discover_packages_path
    tiny = "--tiny_pi05.discover_packages_path=tiny_pi05_backbones"
    flags = ["--policy.type=pi05_jepa", tiny, "--policy.device=cpu",
             "--policy.push_to_hub=false", "--policy.chunk_size=4", "--policy.n_action_steps=2",
             f"--policy.image_resolution=[{PI05_IMAGE_SIZE},{PI05_IMAGE_SIZE}]",
             f"--policy.num_future_tokens={PI05_FUTURE}",
             "--policy.future_offset=3", "--policy.vjepa_teacher_preset=vit_tiny",
             f"--policy.vjepa_teacher_checkpoint={teacher}", f"--policy.tokenizer_name={tokenizer}",
             "--policy.tokenizer_max_length=48", "--policy.wm_warmup_steps=2",
             f"--policy.target_camera_keys={json.dumps(CAMERAS)}"]
    out = tmp_path / "train"
    log = _run([str(BIN / "lerobot-train"), *flags, "--dataset.repo_id=local/jepawam_toy", f"--dataset.root={data}",
                "--batch_size=2", "--num_workers=0", "--log_freq=1", "--save_freq=3", "--steps=3",
                "--wandb.enable=false", f"--output_dir={out}"], tmp_path)
    wm = [float(x) for x in re.findall(r"wm_loss:([0-9.]+)", log)]
    assert wm and min(wm) > 0 and "action_loss:" in log
    ckpt = out / "checkpoints" / "000003" / "pretrained_model"
    saved = load_file(ckpt / "model.safetensors")
    assert int(saved["train_step"]) == 3 and not any("norms_block" in k for k in saved)
    assert_global_quantiles(saved_normaliser_stats(ckpt), data)

    eval_dir = tmp_path / "eval"
    _run([str(BIN / "lerobot-eval"), f"--policy.path={ckpt}", tiny, "--policy.device=cpu", "--env.type=jepawam_toy",
          "--env.discover_packages_path=jepawam_toy_env", "--eval.n_episodes=2", "--eval.batch_size=2",
          f"--output_dir={eval_dir}"], tmp_path)
    assert json.loads((eval_dir / "eval_info.json").read_text())["overall"]["n_episodes"] == 2

