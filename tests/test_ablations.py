"""The paper's design ablations as config switches: each changes exactly what its table row says, and every
one of them trains, saves, deploys, and reads a feature cache that holds its own target."""

import json
import statistics

import pytest
import torch
from helpers import (
    BIN,
    TASKS,
    TOY_REPO,
    _policy_flags,
    _run,
    dataset_config,
    dataset_policy,
    make_batch,
    observation,
    training_batch,
    write_dataset,
)
from lerobot.configs.policies import PreTrainedConfig
from transformers.models.qwen2.modeling_qwen2 import Qwen2DecoderLayer

import lerobot_policy_jepawam.policies.jepa_wam.modeling_jepawam as modeling
from lerobot_policy_jepawam.cli.cache import frame_batches
from lerobot_policy_jepawam.cli.quickstart import recorded_losses
from lerobot_policy_jepawam.data.feature_cache import FeatureCache, build
from lerobot_policy_jepawam.models.representation import encode_current, joint_target
from lerobot_policy_jepawam.models.transition_head import IRepaHead, TransitionHead, spatial_normalise
from lerobot_policy_jepawam.policies.jepa_wam.modeling_jepawam import JepaWamPolicy, camera_frames
from lerobot_policy_jepawam.policies.processor_steps import split_future_frames

SWITCHES = {
    "future": dict(transition_target="future"),
    "endpoint_diff": dict(transition_target="endpoint_diff"),
    "vjepa_only": dict(transition_loss_weight=0.0),
    "layer_1": dict(transition_layer=1),
    "full_hidden": dict(action_conditioning="full_hidden"),
    "irepa": dict(alignment="irepa"),
}


def _policy(make_config, seed=0, **overrides) -> JepaWamPolicy:
    torch.manual_seed(seed)
    return JepaWamPolicy(make_config(**overrides))


@pytest.mark.parametrize("field", ["transition_target", "alignment", "action_conditioning"])
def test_an_unknown_switch_value_is_refused_naming_the_field(make_config, field):
    with pytest.raises(ValueError, match=f"`{field}` must be one of .*got 'nope'"):
        make_config(**{field: "nope"})


def test_transition_layer_is_checked_against_qwen(make_config):
    with pytest.raises(ValueError, match="`transition_layer` counts Qwen's decoder layers from 1"):
        make_config(transition_layer=0)
    with pytest.raises(ValueError, match="`transition_layer` 3 is past Qwen's 2 decoder layers"):
        JepaWamPolicy(make_config(transition_layer=3))


def test_switches_survive_the_saved_config(make_config, tmp_path):
    switches = dict(transition_target="endpoint_diff", transition_layer=1, alignment="irepa",
                    action_conditioning="full_hidden")
    make_config(**switches).save_pretrained(tmp_path)
    loaded = PreTrainedConfig.from_pretrained(tmp_path)
    assert {name: getattr(loaded, name) for name in switches} == switches


@pytest.mark.parametrize("kind", ["future", "endpoint_diff"])
def test_ablated_targets_are_image_path_encodings(make_config, kind):
    policy = _policy(make_config, transition_target=kind)
    assert policy.config.observation_delta_indices == [0, 3]  # frame t+δ is still loaded
    model = policy.model
    images, future = camera_frames(policy.config, split_future_frames(make_batch(), policy.config.camera_keys))
    z_t, target = model.encode(images, future)
    expected = encode_current(model.encoder, future)
    if kind == "endpoint_diff":
        expected = expected - encode_current(model.encoder, images)
    torch.testing.assert_close(target, expected)
    assert not torch.allclose(target, joint_target(model.encoder, images, future), atol=1e-3)


def test_vjepa_only_has_no_head_and_encodes_no_target(make_config, monkeypatch):
    config = make_config(transition_loss_weight=0.0)
    assert config.observation_delta_indices is None  # no future frame is decoded
    assert config.cache_plan().contents == ("current",)  # `jepawam-cache` stores Z_t alone
    policy = _policy(make_config, transition_loss_weight=0.0)
    assert policy.model.transition_head is None
    monkeypatch.setattr(modeling, "transition_target", lambda *a, **k: pytest.fail("a target was encoded"))
    loss, logs = policy(make_batch(with_future=False))
    assert logs["transition_loss"] == 0.0 and loss.item() == pytest.approx(logs["action_loss"])


def test_transition_layer_reads_that_decoder_layers_output(make_config):
    lower = _policy(make_config, transition_layer=1).eval().model.predictor
    last = _policy(make_config).eval().model.predictor
    outputs = {}
    for name, predictor in (("lower", lower), ("last", last)):
        layers = [m for m in predictor.llm.modules() if isinstance(m, Qwen2DecoderLayer)]
        layers[0].register_forward_hook(lambda m, args, out, name=name: outputs.update({name: out}))
    visual = torch.randn(2, 32, 64)
    ids, mask = lower.tokenize(TASKS, torch.device("cpu"))
    q_lower, c_lower, _ = lower(visual, ids, mask)
    q_last, c_last, _ = last(visual, ids, mask)
    assert torch.equal(q_lower, outputs["lower"][:, 1:33])  # decoder layer 1's output at the visual positions
    assert not torch.allclose(q_last, outputs["last"][:, 1:33])
    torch.testing.assert_close(c_lower, c_last)  # the action pathway is untouched


def test_full_hidden_conditions_on_the_whole_sequence_with_padding_masked(make_config, monkeypatch):
    policy = _policy(make_config, action_conditioning="full_hidden").eval()
    model = policy.model
    batch = make_batch(with_future=False)  # task 0 is shorter than task 1, so it is padded
    z_t = encode_current(model.encoder, camera_frames(policy.config, batch)[0])
    ids, prompt_mask = model.predictor.tokenize(batch["task"], z_t.device)
    _, context, mask = model.condition(z_t, batch["task"])
    assert context.shape[1] == z_t.shape[1] + ids.shape[1]  # [<|im_start|>] visual [prompt]: no placeholder rows
    assert torch.equal(mask[:, z_t.shape[1] + 1 :], prompt_mask[:, 1:].bool()) and not mask[0].all()

    expert, state, noise = model.action_expert, policy._state(batch), torch.randn(2, 4, 4)
    actions = expert.sample(context, state, noise, mask)
    padded = context.clone()
    padded[~mask] = 1e3 * torch.randn_like(padded[~mask])
    assert torch.equal(expert.sample(padded, state, noise, mask), actions)
    real = context.clone()
    real[:, 0] += 1.0
    assert not torch.allclose(expert.sample(real, state, noise, mask), actions)
    losses = []
    for ctx in (context, padded):
        torch.manual_seed(0)
        losses.append(expert.loss(ctx, state, batch["action"], None, mask))
    assert torch.equal(*losses)
    masks = []  # and training hands the expert that mask
    monkeypatch.setattr(expert, "loss", lambda *args: masks.append(args[-1]) or losses[0])
    policy(make_batch())
    assert torch.equal(masks[0], mask)

    # End to end: the padded instruction acts in its batch as it acts alone.
    obs = observation(batch)
    alone = {k: v[:1] for k, v in obs.items() if torch.is_tensor(v)} | {"task": obs["task"][:1]}
    torch.testing.assert_close(policy.predict_action_chunk(obs, noise=noise)[:1],
                               policy.predict_action_chunk(alone, noise=noise[:1]), atol=1e-5, rtol=1e-5)


def test_irepa_head_convolves_over_each_views_grid():
    torch.manual_seed(0)
    head = IRepaHead(8, 5, grid=4)
    hidden = torch.randn(1, 2 * 16, 8)

    def touched(token: int) -> set[int]:
        poked = hidden.clone()
        poked[0, token] += 1.0
        return set((head(poked) - head(hidden)).abs().sum(-1)[0].nonzero().flatten().tolist())

    assert touched(5) == {0, 1, 2, 4, 5, 6, 8, 9, 10}  # view 0, row 1, col 1: its 3x3 neighbourhood
    assert touched(16) == {16, 17, 20, 21}  # view 1's corner: zero padding, nothing leaks into view 0


def test_irepa_target_is_normalised_over_each_views_grid(make_config):
    target = 3.0 * torch.randn(2, 2 * 16, 8) + 5.0
    views = spatial_normalise(target, 16).unflatten(1, (2, 16))
    torch.testing.assert_close(views.mean(2), torch.zeros(2, 2, 8), atol=1e-5, rtol=0)
    torch.testing.assert_close(views.std(2, correction=0), torch.ones(2, 2, 8), atol=1e-4, rtol=0)
    # What a view's patches share is gone: a per-view offset of the target leaves the iREPA loss as it was.
    hidden, offset = torch.randn(2, 32, 8), torch.zeros(2, 32, 8)
    offset[:, 16:] = torch.randn(8)
    irepa, token = IRepaHead(8, 8, grid=4), TransitionHead(8, 16, 8)
    torch.testing.assert_close(irepa.loss(hidden, target + offset), irepa.loss(hidden, target))
    assert not torch.allclose(token.loss(hidden, target + offset), token.loss(hidden, target))
    head = _policy(make_config, alignment="irepa").model.transition_head
    assert isinstance(head, IRepaHead) and head.grid == 4  # vit_tiny: 64 px / 16 px patches


@pytest.mark.parametrize("switch", list(SWITCHES))
def test_each_switch_trains_saves_and_deploys(make_config, tmp_path, switch):
    policy = _policy(make_config, **SWITCHES[switch])
    batch = make_batch(with_future=switch != "vjepa_only")
    loss, logs = policy(batch)
    loss.backward()
    assert (logs["transition_loss"] > 0) == (switch != "vjepa_only")
    assert all(p.grad is not None for p in policy.get_optim_params())  # nothing is built that does not train
    policy.eval().save_pretrained(tmp_path / "ckpt")
    obs, noise = observation(batch), torch.randn(2, 4, 4)
    config = PreTrainedConfig.from_pretrained(tmp_path / "ckpt")
    config.deploy_only = True
    deployed = JepaWamPolicy.from_pretrained(tmp_path / "ckpt", config=config)
    torch.testing.assert_close(deployed.predict_action_chunk(obs, noise=noise),
                               policy.predict_action_chunk(obs, noise=noise), atol=1e-4, rtol=1e-4)


def test_the_cache_holds_its_target_and_a_run_wanting_another_is_refused(backbones, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    data = write_dataset(tmp_path / "data", episodes=2, length=10)
    config = dataset_config(backbones, transition_target="future")
    policy, pre, meta = dataset_policy(config, data)
    plan = config.cache_plan()
    dataset = LeRobotDataset(TOY_REPO, root=data, return_uint8=True, delta_timestamps=plan.delta_timestamps(meta))
    build(tmp_path / "cache", plan.describe(meta), plan.encoder,
          frame_batches(dataset, pre, plan, batch_size=4, num_workers=0), shard_size=8, show_progress=False)
    cache = FeatureCache(tmp_path / "cache")
    assert cache.meta["transition_target"] == "future"
    live = pre(training_batch(config, meta, data, [0, 9, 13]))
    _, future = camera_frames(config, live)
    torch.testing.assert_close(cache.lookup("target", live["index"], "cpu"),
                               encode_current(policy.model.encoder, future), atol=1e-2, rtol=1e-2)

    cached = dict(feature_cache=str(tmp_path / "cache"))
    batch = pre(training_batch(dataset_config(backbones, **cached), meta, data, [0, 1]))
    joint, _, _ = dataset_policy(dataset_config(backbones, **cached), data)
    with pytest.raises(ValueError, match="transition_target: cache has 'future', needed 'joint'"):
        joint.forward(batch)
    for settings in (dict(transition_target="future"), dict(transition_loss_weight=0.0)):  # V-JEPA only reads Z_t
        reader, _, _ = dataset_policy(dataset_config(backbones, **cached, **settings), data)
        assert reader.forward(batch)[1]["action_loss"] > 0


def test_full_size_irepa_head():
    with torch.device("meta"):
        irepa, token = IRepaHead(896, 1024, grid=24), TransitionHead(896, 2048, 1024)
    count = lambda module: sum(p.numel() for p in module.parameters()) / 1e6  # noqa: E731
    assert count(irepa) == pytest.approx(8.26, rel=0.01) and count(token) == pytest.approx(3.94, rel=0.01)


@pytest.mark.slow
def test_the_ablated_policy_trains_and_evaluates_through_lerobots_clis(backbones, tmp_path):
    """A seeded run's loss record: both losses fall over its 40 steps (the mean of the last 10 below that of the
    first 10). The learning rate is the tiny model's tenfold and each sample takes 8 flow draws: at its own the
    action loss falls too little in 40 steps to tell from one batch of random frames to the next."""
    data = write_dataset(tmp_path / "data")
    switches = dict(transition_target="endpoint_diff", transition_layer=1, alignment="irepa",
                    action_conditioning="full_hidden")
    out = tmp_path / "train"
    _run([str(BIN / "lerobot-train"), "--policy.type=jepa_wam", *_policy_flags(backbones),
          *[f"--policy.{k}={v}" for k, v in switches.items()], "--policy.optimizer_lr=1e-2",
          "--policy.flow_samples_per_condition=8", f"--policy.loss_log={out / 'losses.jsonl'}",
          "--dataset.repo_id=local/jepawam_toy", f"--dataset.root={data}", "--batch_size=4", "--num_workers=0",
          "--log_freq=10", "--steps=40", "--save_freq=40", "--seed=1", "--wandb.enable=false", f"--output_dir={out}"],
         tmp_path)
    steps, terms = recorded_losses(out / "losses.jsonl")
    assert steps == list(range(1, 41)) and min(terms["transition_loss"]) > 0
    for term in ("action_loss", "transition_loss"):
        assert statistics.mean(terms[term][-10:]) < statistics.mean(terms[term][:10]), (term, terms[term])
    ckpt = out / "checkpoints" / "000040" / "pretrained_model"
    saved = json.loads((ckpt / "config.json").read_text())
    assert {k: saved[k] for k in switches} == switches
    eval_dir = tmp_path / "eval"
    _run([str(BIN / "lerobot-eval"), f"--policy.path={ckpt}", "--policy.device=cpu", "--policy.deploy_only=true",
          "--env.type=jepawam_toy", "--env.discover_packages_path=jepawam_toy_env",
          "--eval.n_episodes=2", "--eval.batch_size=2", f"--output_dir={eval_dir}"], tmp_path)
    assert json.loads((eval_dir / "eval_info.json").read_text())["overall"]["n_episodes"] == 2
