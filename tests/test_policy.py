import copy

import pytest
import torch
from helpers import CAMERAS, STATE_DIM, make_batch, observation
from lerobot.utils.constants import ACTION, OBS_STATE

from lerobot_policy_jepawam.models.predictor import build_prompt
from lerobot_policy_jepawam.models.transition_head import patch_cosine_distance
from lerobot_policy_jepawam.policies.jepa_wam.modeling_jepawam import JepaWamPolicy, camera_frames
from lerobot_policy_jepawam.policies.processor_steps import split_future_frames


def _policy(make_config, seed=0, **overrides) -> JepaWamPolicy:
    torch.manual_seed(seed)
    return JepaWamPolicy(make_config(**overrides))


def _losses(policy, batch, seed=1):
    torch.manual_seed(seed)
    return policy(batch)[1]


def test_forward_does_not_mutate_the_batch_and_logs_both_losses(make_config):
    policy = _policy(make_config)
    batch = make_batch()
    before = copy.deepcopy(batch)
    loss, logs = policy(batch)
    assert set(logs) == {"action_loss", "transition_loss"} and all(isinstance(v, float) for v in logs.values())
    assert loss.item() == pytest.approx(logs["action_loss"] + 0.5 * logs["transition_loss"], rel=1e-5)
    assert batch.keys() == before.keys()
    for key, value in before.items():
        assert torch.equal(batch[key], value) if torch.is_tensor(value) else batch[key] == value


def test_future_frame_changes_transition_loss_only(make_config):
    """No future information reaches the action pathway: Z_t is encoded from O_t in its own pass."""
    policy = _policy(make_config).eval()
    batch = make_batch()
    other = {k: v.clone() if torch.is_tensor(v) else v for k, v in batch.items()}
    for cam in CAMERAS:
        other[cam][:, 1] = torch.rand_like(other[cam][:, 1])
    a, b = _losses(policy, batch), _losses(policy, other)
    assert a["action_loss"] == b["action_loss"]
    assert a["transition_loss"] != b["transition_loss"]
    noise = torch.randn(2, 4, 4)
    obs, obs_other = observation(batch), observation(other)
    policy.reset()
    action = policy.select_action(obs, noise=noise)
    policy.reset()
    assert torch.equal(action, policy.select_action(obs_other, noise=noise))


def test_transition_gradient_reaches_predictor_not_encoder(make_config):
    policy = _policy(make_config)
    policy.train()
    model = policy.model
    batch = make_batch()
    z_t, target = model.encode(*camera_frames(policy.config, split_future_frames(batch, policy.config.camera_keys)))
    q_wm, *_ = model.condition(z_t, batch["task"])
    patch_cosine_distance(model.transition_head(q_wm), target).backward()
    lora = [p for n, p in model.predictor.llm.named_parameters() if "lora_B" in n]
    assert lora and all(p.grad is not None and p.grad.abs().sum() > 0 for p in lora)
    assert model.predictor.projector[0].weight.grad.abs().sum() > 0
    assert all(p.grad is None and not p.requires_grad for p in model.encoder.parameters())
    assert all(p.grad is None for p in model.action_expert.parameters())


def test_transition_loss_is_zero_for_a_perfect_prediction():
    target = torch.randn(2, 32, 64)
    assert patch_cosine_distance(3.0 * target, target).item() == pytest.approx(0.0, abs=1e-6)
    assert patch_cosine_distance(-target, target).item() == pytest.approx(2.0, abs=1e-6)


def test_placeholder_readout_is_independent_of_padding(make_config):
    """A short instruction padded to a long one's length yields the states it yields alone."""
    policy = _policy(make_config).eval()
    predictor = policy.model.predictor
    short, long_ = "pick up the red block", "push the block to the green target, then pick it up and place it"
    visual = torch.randn(2, 32, 64)
    ids, mask = predictor.tokenize([short, long_], torch.device("cpu"))
    assert mask[0].sum() < mask[1].sum()  # the short prompt really is right-padded
    q_batch, c_batch, _ = predictor(visual, ids, mask)
    ids1, mask1 = predictor.tokenize([short], torch.device("cpu"))
    q_alone, c_alone, _ = predictor(visual[:1], ids1, mask1)
    torch.testing.assert_close(c_batch[:1], c_alone, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(q_batch[:1], q_alone, atol=1e-5, rtol=1e-5)
    assert c_batch.shape == (2, 64, 64) and q_batch.shape == (2, 32, 64)


def test_sequence_layout_places_visual_tokens_after_the_first_prompt_token(make_config):
    predictor = _policy(make_config).model.predictor
    ids, _ = predictor.tokenize(["stack the cups"], torch.device("cpu"))
    assert predictor.tokenizer.decode(ids[0]) == build_prompt("stack the cups")
    assert predictor.tokenizer.convert_ids_to_tokens(int(ids[0, 0])) == "<|im_start|>"


@pytest.mark.parametrize("prediction", ["velocity", "x"])
def test_both_flow_objectives_train(make_config, prediction):
    policy = _policy(make_config, action_prediction=prediction, action_expert_dropout=0.0, state_dropout=0.0,
                     lora_dropout=0.0)
    policy.train()
    optim = torch.optim.AdamW(policy.get_optim_params(), lr=3e-3)
    batch = make_batch(batch_size=2)

    def action_loss():
        torch.manual_seed(123)  # same noise and flow times every time
        return policy(batch)[1]["action_loss"]

    first = action_loss()
    for _ in range(25):
        torch.manual_seed(123)
        loss, _ = policy(batch)
        optim.zero_grad()
        loss.backward()
        optim.step()
    assert action_loss() < 0.5 * first
    policy.eval()
    assert policy.predict_action_chunk(observation(batch)).shape == (2, 4, 4)


def test_padded_action_steps_do_not_count(make_config, monkeypatch):
    policy = _policy(make_config, action_prediction="x").eval()  # x-prediction: the target is the chunk itself
    expert = policy.model.action_expert
    monkeypatch.setattr(expert, "_output", lambda noisy, *a: torch.zeros_like(noisy))
    batch = make_batch()
    batch["action_is_pad"][:, 2:] = True
    expected = batch[ACTION][:, :2].pow(2).mean().item()
    assert _losses(policy, batch)["action_loss"] == pytest.approx(expected, rel=1e-5)


@pytest.mark.parametrize("conditioning", ["placeholders", "full_hidden"])
def test_several_flow_draws_per_sample_are_the_sample_repeated(make_config, conditioning):
    """k draws of (t, eps) per sample: the loss of the batch with each sample repeated k times, one draw each,
    Qwen run once; padded steps and the `full_hidden` key mask repeat with their sample."""
    policy = _policy(make_config, flow_samples_per_condition=3, action_conditioning=conditioning).eval()
    expert = policy.model.action_expert
    batch = make_batch()
    batch["action_is_pad"][0, 2:] = True
    with torch.no_grad():
        _, context, mask = policy.model.condition(torch.randn(2, 8, policy.model.encoder.embed_dim), batch["task"])
    args = (context, batch[OBS_STATE][:, 0], batch[ACTION], batch["action_is_pad"], mask)

    def loss(*inputs):
        torch.manual_seed(5)
        with torch.no_grad():
            return expert.loss(*inputs).item()

    drawn = loss(*args)
    expert.samples_per_condition = 1
    assert drawn == pytest.approx(loss(*(None if x is None else x.repeat_interleave(3, 0) for x in args)), rel=1e-6)
    assert loss(*args) != pytest.approx(drawn, rel=1e-3)  # and not one draw per sample


def test_deployment_runs_neither_target_nor_transition_head(make_config, monkeypatch):
    import lerobot_policy_jepawam.policies.jepa_wam.modeling_jepawam as modeling

    policy = _policy(make_config).eval()
    monkeypatch.setattr(modeling, "transition_target", lambda *a, **k: pytest.fail("target encoded at deployment"))
    policy.model.transition_head.register_forward_pre_hook(lambda *a: pytest.fail("transition head ran"))
    obs = observation(make_batch())
    before = copy.deepcopy(obs)
    actions = [policy.select_action(obs) for _ in range(3)]
    assert all(a.shape == (2, 4) for a in actions)
    for key, value in before.items():
        assert torch.equal(obs[key], value) if torch.is_tensor(value) else obs[key] == value


def test_action_queue_serves_n_action_steps_then_replans(make_config):
    policy = _policy(make_config).eval()
    obs = observation(make_batch())
    noise = torch.randn(2, 4, 4)
    chunk = policy.predict_action_chunk(obs, noise=noise)
    policy.reset()
    first = policy.select_action(obs, noise=noise)
    second = policy.select_action(obs, noise=noise)
    torch.testing.assert_close(torch.stack([first, second], 1), chunk[:, :2])
    assert len(policy._action_queue) == 0


def test_save_load_gives_identical_weights_and_actions(make_config, tmp_path):
    policy = _policy(make_config).eval()
    policy.save_pretrained(tmp_path / "ckpt")
    # The checkpoint alone must suffice: no Qwen dir, no V-JEPA file.
    policy.config.qwen_model = str(tmp_path / "gone")
    policy.config.vjepa_checkpoint = str(tmp_path / "gone.pt")
    loaded = JepaWamPolicy.from_pretrained(tmp_path / "ckpt")
    assert loaded.state_dict().keys() == policy.state_dict().keys()
    for key, value in policy.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value), key
    obs = observation(make_batch())
    noise = torch.randn(2, 4, 4)
    assert torch.equal(loaded.predict_action_chunk(obs, noise=noise), policy.predict_action_chunk(obs, noise=noise))


def test_training_freezes_what_the_paper_freezes(make_config):
    policy = _policy(make_config)
    trainable = {n for n, p in policy.named_parameters() if p.requires_grad}
    assert not any(n.startswith("model.encoder.") for n in trainable)
    base_llm = [n for n in trainable if n.startswith("model.predictor.llm.") and "lora_" not in n]
    assert base_llm == []  # LoRA only
    assert any(n.startswith("model.predictor.projector.") for n in trainable)  # no VL init: projector trains
    full = _policy(make_config, use_lora=False)
    assert all(p.requires_grad for n, p in full.named_parameters() if n.startswith("model.predictor.llm."))


def test_bad_inputs_name_the_key(make_config):
    policy = _policy(make_config).eval()
    obs = observation(make_batch())
    with pytest.raises(KeyError, match="observation.images.wrist"):
        policy.select_action({k: v for k, v in obs.items() if k != "observation.images.wrist"})
    with pytest.raises(ValueError, match="observation.images.front"):
        policy.select_action(obs | {"observation.images.front": obs["observation.images.front"][..., :40]})
    with pytest.raises(ValueError, match="observation.images.front"):
        policy.select_action(obs | {"observation.images.front": (obs["observation.images.front"] * 255).byte()})
    with pytest.raises(ValueError, match=OBS_STATE):
        policy.select_action(obs | {OBS_STATE: obs[OBS_STATE][:, :3]})
    bad_state = obs[OBS_STATE].clone()
    bad_state[0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        policy.select_action(obs | {OBS_STATE: bad_state})
    with pytest.raises(ValueError, match="task"):
        policy.select_action(obs | {"task": ["", "go"]})
    with pytest.raises(KeyError, match="task"):
        policy.select_action({k: v for k, v in obs.items() if k != "task"})
    with pytest.raises(ValueError, match="channels first"):
        policy.select_action(obs | {"observation.images.front": obs["observation.images.front"].permute(0, 2, 3, 1)})
    with pytest.raises(ValueError, match="max_prompt_tokens"):
        policy.select_action(obs | {"task": ["word " * 200, "go"]})


def test_config_checks_cameras_against_features(make_config):
    with pytest.raises(ValueError, match=r"observation.images.top.*--policy.camera_keys"):
        JepaWamPolicy(make_config(camera_keys=["observation.images.front", "observation.images.top"]))


def test_cached_condition_keys_values_match_the_plain_euler_loop(make_config):
    expert = _policy(make_config).eval().model.action_expert
    context, state, noise = torch.randn(2, 64, 64), torch.randn(2, 6), torch.randn(2, 4, 4)
    x = noise.clone()
    for k in range(expert.num_inference_steps):  # reference: keys/values recomputed at every step
        t = torch.full((2,), k / expert.num_inference_steps)
        x = x + expert.velocity(x, t, state, context) / expert.num_inference_steps
    torch.testing.assert_close(expert.sample(context, state, noise), x, atol=1e-5, rtol=1e-5)


def test_half_precision_only_where_native(make_config, monkeypatch):
    from lerobot_policy_jepawam.policies.jepa_wam import precision
    from lerobot_policy_jepawam.policies.jepa_wam.precision import compute_dtype

    assert compute_dtype(make_config(dtype="bfloat16"), "cuda") is torch.bfloat16
    assert compute_dtype(make_config(dtype="float16"), "cuda") is torch.float16
    assert compute_dtype(make_config(dtype="float32"), "cuda") is None
    for native in (True, False):
        monkeypatch.setattr(precision, "cpu_has_native", lambda dtype, native=native: native)
        assert compute_dtype(make_config(dtype="bfloat16"), "cpu") is (torch.bfloat16 if native else None)
    assert compute_dtype(make_config(dtype="float32"), "cpu") is None


X86_CPUINFO = """processor\t: 0
flags\t\t: fpu sse avx2 avx512f avx512bw avx512vl avx512dq avx512_vnni
bogomips\t: 4000.00
"""
ARM_CPUINFO = "processor\t: 0\nFeatures\t: fp asimd asimdhp bf16 sve\nCPU part\t: 0xd40\n"


def test_half_precision_is_native_only_under_its_cpu_flags(tmp_path, monkeypatch):
    """Plain AVX-512, where torch's mkldnn check says bf16 is supported and oneDNN emulates it, is not native."""
    from lerobot_policy_jepawam.policies.jepa_wam import precision
    from lerobot_policy_jepawam.policies.jepa_wam.precision import cpu_flags, cpu_has_native

    (tmp_path / "x86").write_text(X86_CPUINFO)
    (tmp_path / "arm").write_text(ARM_CPUINFO)
    assert {"avx512f", "avx512_vnni"} <= cpu_flags(tmp_path / "x86") and "4000.00" not in cpu_flags(tmp_path / "x86")
    assert {"asimdhp", "bf16"} <= cpu_flags(tmp_path / "arm")
    assert cpu_flags(tmp_path / "absent") == set()
    for flags, bf16, fp16 in [(cpu_flags(tmp_path / "x86"), False, False), ({"avx512f", "avx512_bf16"}, True, False),
                              ({"amx_bf16", "amx_fp16"}, True, True), ({"avx512_fp16"}, False, True),
                              (cpu_flags(tmp_path / "arm"), True, True), (set(), False, False)]:
        monkeypatch.setattr(precision, "cpu_flags", lambda flags=flags: flags)
        assert (cpu_has_native(torch.bfloat16), cpu_has_native(torch.float16)) == (bf16, fp16), flags


def test_bf16_policy_holds_frozen_weights_in_bf16_without_changing_a_result(make_config, monkeypatch, tmp_path):
    from lerobot_policy_jepawam.data.feature_cache import encoder_fingerprint
    from lerobot_policy_jepawam.policies.jepa_wam import precision

    obs, noise, batch = observation(make_batch()), torch.randn(2, 4, 4), make_batch()
    fp32 = _policy(make_config).eval()
    reference = fp32.predict_action_chunk(obs, noise=noise)
    with torch.autocast("cpu", dtype=torch.bfloat16):  # what autocast alone, over fp32 weights, computes
        reference_bf16 = fp32.predict_action_chunk(obs, noise=noise)
        reference_loss = fp32.train().forward(batch)[0]
    for native in (True, False):
        monkeypatch.setattr(precision, "cpu_has_native", lambda dtype, native=native: native)
        half = _policy(make_config, dtype="bfloat16")
        half.load_state_dict(fp32.state_dict())
        actions = half.eval().predict_action_chunk(obs, noise=noise)
        assert actions.dtype == torch.float32
        assert torch.equal(actions, reference_bf16 if native else reference)
        held = torch.bfloat16 if native else torch.float32
        encoder_block, qwen_layer = half.model.encoder.blocks[0], half.model.predictor.llm.base_model.model.layers[0]
        assert encoder_block.attn.qkv.weight.dtype == encoder_block.mlp.fc1.bias.dtype == held
        assert qwen_layer.self_attn.q_proj.base_layer.weight.dtype == held
        assert qwen_layer.mlp.down_proj.base_layer.weight.dtype == held
        trained = [p for p in half.parameters() if p.requires_grad]
        assert trained and all(p.dtype == torch.float32 for p in trained)  # LoRA, projector, head, DiT: fp32 masters
        for fp32_kept in (encoder_block.norm1.weight, qwen_layer.input_layernorm.weight,
                          half.model.predictor.llm.get_input_embeddings().weight):
            assert fp32_kept.dtype == torch.float32
        assert encoder_fingerprint(half.model.encoder) == encoder_fingerprint(fp32.model.encoder)
    # The held policy as set up last (native) trains with the same loss, and its checkpoint holds the bf16 weights.
    monkeypatch.setattr(precision, "cpu_has_native", lambda dtype: True)
    half = _policy(make_config, dtype="bfloat16")
    half.load_state_dict(fp32.state_dict())
    loss, _ = half.train().forward(batch)
    assert torch.equal(loss, reference_loss)
    loss.backward()
    assert all(p.grad is not None for p in half.parameters() if p.requires_grad)
    half.save_pretrained(tmp_path / "ckpt")
    monkeypatch.setattr(precision, "cpu_has_native", lambda dtype: False)
    loaded = JepaWamPolicy.from_pretrained(tmp_path / "ckpt")
    assert loaded.compute_dtype is None and all(p.dtype == torch.float32 for p in loaded.parameters())
    weight = "model.encoder.blocks.0.attn.qkv.weight"
    assert torch.equal(loaded.state_dict()[weight], half.state_dict()[weight].float())


def test_compiles_only_when_asked_and_trains_and_acts_through_the_compiled_blocks(make_config, monkeypatch):
    """torch.compile is spied on here (inductor itself is the slow test's): it must be given the encoder, Qwen and the
    DiT, and a training step and an action chunk must run through what it returned."""
    compiled, called = [], []

    def compile_spy(forward, *args, **kwargs):
        compiled.append(forward.__self__)

        def run(*inputs, **kw):
            called.append(forward.__self__)
            return forward(*inputs, **kw)

        return run

    monkeypatch.setattr(torch, "compile", compile_spy)
    eager = _policy(make_config)
    assert compiled == []
    policy = _policy(make_config, compile_model=True)
    blocks = [policy.model.encoder, policy.model.predictor.llm, policy.model.action_expert.model]
    assert compiled == blocks
    assert policy.state_dict().keys() == eager.state_dict().keys()
    for run in (lambda: policy.forward(make_batch()),
                lambda: policy.eval().predict_action_chunk(observation(make_batch(with_future=False)))):
        called.clear()
        run()
        assert all(any(c is block for c in called) for block in blocks), [type(c).__name__ for c in called]


@pytest.mark.slow
def test_compiled_policy_acts_as_the_eager_one_and_trains(make_config):
    """torch.compile (inductor, ~2 min on 2 cores) on the deployment and the training path."""
    eager = _policy(make_config).eval()
    compiled = _policy(make_config, compile_model=True).eval()
    compiled.load_state_dict(eager.state_dict())
    obs, noise = observation(make_batch()), torch.randn(2, 4, 4)
    torch.testing.assert_close(compiled.predict_action_chunk(obs, noise=noise),
                               eager.predict_action_chunk(obs, noise=noise), rtol=1e-4, atol=1e-5)
    loss, _ = compiled.train()(make_batch())  # inductor draws its own dropout masks: same loss only in law
    loss.backward()
    assert torch.isfinite(loss) and all(p.grad is not None for p in compiled.parameters() if p.requires_grad)


def test_deploy_only_merges_lora_holds_every_matrix_in_bf16_and_acts_as_the_trained_policy(make_config, monkeypatch,
                                                                                          tmp_path):
    from lerobot_policy_jepawam.policies.jepa_wam import precision

    monkeypatch.setattr(precision, "cpu_has_native", lambda dtype: True)
    trained = _policy(make_config, dtype="bfloat16").eval()
    lora_b = [m.weight for name, m in trained.named_modules() if name.endswith("lora_B.default")]
    with torch.no_grad():  # as after training: a LoRA that changes Qwen (it starts at zero)
        for weight in lora_b:
            weight.normal_(std=0.5)
    trained.save_pretrained(tmp_path / "ckpt")
    obs, noise = observation(make_batch()), torch.randn(2, 4, 4)
    reference = trained.predict_action_chunk(obs, noise=noise)
    with torch.no_grad():
        for weight in lora_b:
            weight.zero_()
    without_lora = trained.predict_action_chunk(obs, noise=noise)

    config = copy.deepcopy(trained.config)
    config.deploy_only = True
    deployed = JepaWamPolicy.from_pretrained(tmp_path / "ckpt", config=config)
    qwen_layer = deployed.model.predictor.llm.base_model.model.layers[0]
    assert qwen_layer.self_attn.q_proj.merged and qwen_layer.mlp.down_proj.merged
    assert not any(p.requires_grad for p in deployed.parameters())
    matrices = [m.weight for m in deployed.modules() if isinstance(m, torch.nn.Linear)]
    assert len(matrices) > 50 and all(w.dtype == torch.bfloat16 for w in matrices)  # the DiT's and projector's too
    assert deployed.model.action_expert.model.transformer_blocks[0].ff.net[2].weight.dtype == torch.bfloat16
    assert deployed.model.predictor.llm.get_input_embeddings().weight.dtype == torch.float32
    actions = deployed.predict_action_chunk(obs, noise=noise)
    # Merging rounds W + BA to bf16 once instead of adding BA x to W x: equal within bf16, far from no LoRA at all.
    error, lora_effect = (actions - reference).abs().max(), (without_lora - reference).abs().max()
    assert error < 0.05 * lora_effect, (error, lora_effect)

    with pytest.raises(ValueError, match="deploy_only"):
        deployed.get_optim_params()
    with pytest.raises(ValueError, match="deploy_only"):
        deployed.save_pretrained(tmp_path / "again")


def test_deploy_only_without_lora_is_bit_exact_with_the_trainable_policy(make_config, monkeypatch):
    from lerobot_policy_jepawam.policies.jepa_wam import precision

    monkeypatch.setattr(precision, "cpu_has_native", lambda dtype: True)
    trainable = _policy(make_config, dtype="bfloat16", use_lora=False).eval()
    deployed = _policy(make_config, dtype="bfloat16", use_lora=False, deploy_only=True)
    deployed.load_state_dict(trainable.state_dict())  # fp32 masters rounded into the held bf16 weights
    assert deployed.model.action_expert.state_encoder.layer1.weight.dtype == torch.bfloat16
    obs, noise = observation(make_batch()), torch.randn(2, 4, 4)
    assert torch.equal(deployed.eval().predict_action_chunk(obs, noise=noise),
                       trainable.predict_action_chunk(obs, noise=noise))


def test_the_frame_split_takes_either_spelling_of_a_camera_and_leaves_other_keys():
    """LeRobot's MetaWorld names its one camera `observation.image`, other datasets `observation.images.<name>`."""
    frames = torch.rand(2, 2, 3, 8, 8)
    for camera in ("observation.image", "observation.images.front"):
        batch = {camera: frames, OBS_STATE: torch.rand(2, 2, STATE_DIM), "action": torch.rand(2, 4, 4)}
        split = split_future_frames(batch, [camera])
        assert torch.equal(split[camera], frames[:, 0]) and torch.equal(split[camera + ".future"], frames[:, 1])
        assert torch.equal(split[OBS_STATE], batch[OBS_STATE][:, 0]) and split["action"] is batch["action"]
    at_deployment = {"observation.image": frames[:, 0], OBS_STATE: torch.rand(2, STATE_DIM)}
    assert split_future_frames(at_deployment, ["observation.image"]) is at_deployment
