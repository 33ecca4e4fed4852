"""`jepawam-import`: the authors' released checkpoint layout -> a jepa_wam pretrained_model directory.

The release checkpoints here are written from the layout the authors' code saves (`torch.load(pt)["model"]`,
five groups, PEFT-wrapped Qwen with LoRA unmerged), spelled out below independently of the policy's own names.
"""

import json
import logging
import math
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from helpers import BIN, _run, write_dataset
from lerobot.configs.policies import PreTrainedConfig
from lerobot.processor import PolicyProcessorPipeline
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
from lerobot.utils.constants import OBS_STATE
from peft import LoraConfig, get_peft_model
from safetensors import safe_open
from safetensors.torch import load_file
from transformers import AutoConfig, AutoTokenizer, Qwen2Config, Qwen2ForCausalLM

from lerobot_policy_jepawam.cli.import_release import main
from lerobot_policy_jepawam.policies.jepa_wam.modeling_jepawam import JepaWamPolicy
from lerobot_policy_jepawam.release import importer as release_import
from lerobot_policy_jepawam.release.importer import RUN_DEFAULTS, build_release_policy, import_release
from lerobot_policy_jepawam.release.processor import ReleaseGripperStep
from lerobot_policy_jepawam.testing.tiny import QWEN25_05B

PEFT = "llm.base_model.model."
TINY = dict(d_vis=64, vis_depth=2, vis_mlp=128, patch=16, lora=4, inner=64, dit_layers=2, fm_hidden=32, future=4,
            cos_hidden=32, state=8, action=7, positions=1024)
FULL = dict(d_vis=1024, vis_depth=24, vis_mlp=4096, patch=16, lora=32, inner=1536, dit_layers=16, fm_hidden=1024,
            future=32, cos_hidden=2048, state=8, action=7, positions=1024)
# Not in the weights: settings of the run's config.json, as their training writes it.
RUN_VLA = dict(action_horizon=20, flow_gr00t_placeholder_tokens=8, lora_alpha=8, lora_dropout=0.1,
               lora_target_modules="all-linear", fm_num_inference_timesteps=4, fm_num_timestep_buckets=1000,
               fm_noise_beta_alpha=1.5, fm_noise_beta_beta=1.0, fm_noise_s=0.999, fm_state_dropout=0.5,
               fm_add_pos_embed=True, lambda_visual_token_cosine=0.5, visual_token_pair_offset=31,
               base_vlm="prism-qwen25-vjepa21-vitl-384px+0_5b+stage-finetune+x7")
TINY_CONSTANTS = {"action_placeholder_token_id": 100}  # inside the tiny vocabulary
# A run config.json as their training script wrote it at the release (artifacts/release_schema/make_config_json.py).
RELEASE_SCHEMA = Path(__file__).parent / "artifacts" / "release_schema" / "config.json"


def release_layout(s: dict, qwen) -> dict[str, dict[str, tuple[int, ...]]]:
    """Group -> {release key: shape}."""
    d, m, p = s["d_vis"], s["vis_mlp"], s["patch"]
    vision = {"img_mod_embed": (1, 1, d), "video_mod_embed": (1, 1, d), "patch_embed.proj.weight": (d, 3, 2, p, p),
              "patch_embed.proj.bias": (d,), "patch_embed_img.proj.weight": (d, 3, 1, p, p),
              "patch_embed_img.proj.bias": (d,)}
    for i in range(s["vis_depth"]):
        for name, shape in {"norm1.weight": (d,), "norm1.bias": (d,), "attn.qkv.weight": (3 * d, d),
                            "attn.qkv.bias": (3 * d,), "attn.proj.weight": (d, d), "attn.proj.bias": (d,),
                            "norm2.weight": (d,), "norm2.bias": (d,), "mlp.fc1.weight": (m, d), "mlp.fc1.bias": (m,),
                            "mlp.fc2.weight": (d, m), "mlp.fc2.bias": (d,)}.items():
            vision[f"blocks.{i}.{name}"] = shape
    vision |= {f"norms_block.{i}.{w}": (d,) for i in range(4) for w in ("weight", "bias")}

    h, r, ff = qwen.hidden_size, s["lora"], qwen.intermediate_size
    kv = qwen.num_key_value_heads * (qwen.hidden_size // qwen.num_attention_heads)
    vocab = math.ceil(qwen.release_vocab / 64) * 64  # Prismatic: len(tokenizer) rounded up to 64
    llm = {f"{PEFT}model.embed_tokens.weight": (vocab, h), f"{PEFT}model.norm.weight": (h,),
           f"{PEFT}lm_head.weight": (vocab, h)}
    for i in range(qwen.num_hidden_layers):
        layer = f"{PEFT}model.layers.{i}."
        for name, (out, inp, bias) in {"self_attn.q_proj": (h, h, True), "self_attn.k_proj": (kv, h, True),
                                       "self_attn.v_proj": (kv, h, True), "self_attn.o_proj": (h, h, False),
                                       "mlp.gate_proj": (ff, h, False), "mlp.up_proj": (ff, h, False),
                                       "mlp.down_proj": (h, ff, False)}.items():
            llm[f"{layer}{name}.base_layer.weight"] = (out, inp)
            if bias:
                llm[f"{layer}{name}.base_layer.bias"] = (out,)
            llm[f"{layer}{name}.lora_A.default.weight"] = (r, inp)
            llm[f"{layer}{name}.lora_B.default.weight"] = (out, r)
        llm |= {f"{layer}input_layernorm.weight": (h,), f"{layer}post_attention_layernorm.weight": (h,)}

    inner, hid = s["inner"], s["fm_hidden"]
    head = {}

    def linear(name, out, inp):
        head[f"{name}.weight"], head[f"{name}.bias"] = (out, inp), (out,)

    linear("model.timestep_encoder.timestep_embedder.linear_1", inner, 256)
    linear("model.timestep_encoder.timestep_embedder.linear_2", inner, inner)
    for i in range(s["dit_layers"]):
        block, context = f"model.transformer_blocks.{i}.", h if i % 2 == 0 else inner
        linear(block + "norm1.linear", 2 * inner, inner)
        linear(block + "attn1.to_q", inner, inner)
        linear(block + "attn1.to_k", inner, context)
        linear(block + "attn1.to_v", inner, context)
        linear(block + "attn1.to_out.0", inner, inner)
        linear(block + "ff.net.0.proj", 4 * inner, inner)
        linear(block + "ff.net.2", inner, 4 * inner)
    linear("model.proj_out_1", 2 * inner, inner)
    linear("model.proj_out_2", hid, inner)
    linear("state_encoder.layer1", hid, s["state"])
    linear("state_encoder.layer2", inner, hid)
    linear("action_encoder.W1", inner, s["action"])
    linear("action_encoder.W2", inner, 2 * inner)
    linear("action_encoder.W3", inner, inner)
    linear("action_decoder.layer1", hid, hid)
    linear("action_decoder.layer2", s["action"], hid)
    head |= {"future_tokens.weight": (s["future"], inner), "position_embedding.weight": (s["positions"], inner)}
    cosine = {"fc1.weight": (s["cos_hidden"], h), "fc1.bias": (s["cos_hidden"],), "fc2.weight": (d, s["cos_hidden"]),
              "fc2.bias": (d,)}
    return {"vision_backbone": {f"featurizer.{k}": v for k, v in vision.items()}, "llm_backbone": llm,
            "projector": {"projector.0.weight": (h, d), "projector.0.bias": (h,), "projector.2.weight": (h, h),
                          "projector.2.bias": (h,)}, "action_head": head, "visual_token_cosine_head": cosine}


def statistics() -> dict:
    def entry(n, mask=None):
        e = {"q01": [-0.5 - 0.1 * i for i in range(n)], "q99": [0.5 + 0.2 * i for i in range(n)],
             "mean": [0.0] * n, "std": [1.0] * n, "min": [-1.0] * n, "max": [1.0] * n}
        return e | ({"mask": mask} if mask else {})

    suite = {"action": entry(7, [True] * 6 + [False]), "proprio": entry(8), "num_transitions": 10,
             "num_trajectories": 2}
    return {"libero_spatial_no_noops": suite, "libero_goal_no_noops": suite}


def tiny_qwen_config(backbones):
    config = AutoConfig.from_pretrained(backbones.qwen)
    config.release_vocab = len(AutoTokenizer.from_pretrained(backbones.qwen))
    return config


def write_release(root, backbones, vla=None, edit=None, run_config=None):
    """A tiny release run directory; `edit(groups)` alters the tensors before saving, `run_config` replaces the
    config.json of RUN_VLA (+ `vla`)."""
    torch.manual_seed(0)
    layout = release_layout(TINY, tiny_qwen_config(backbones))
    groups = {g: {k: torch.randn(shape) * 0.1 for k, shape in keys.items()} for g, keys in layout.items()}
    groups["vision_backbone"] = {k: v.bfloat16() for k, v in groups["vision_backbone"].items()}  # as released
    groups["llm_backbone"][f"{PEFT}lm_head.weight"] = groups["llm_backbone"][f"{PEFT}model.embed_tokens.weight"]
    if edit:
        edit(groups)
    (root / "checkpoints").mkdir(parents=True)
    (root / "config.json").write_text(json.dumps(run_config or {"vla": RUN_VLA | (vla or {})}))
    (root / "dataset_statistics.json").write_text(json.dumps(statistics()))
    path = root / "checkpoints" / "step-000010-epoch-01-loss=0.1000.pt"
    torch.save({"model": groups}, path)
    return path, groups


@pytest.fixture(scope="module")
def imported(backbones, tmp_path_factory):
    root = tmp_path_factory.mktemp("release")
    checkpoint, groups = write_release(root / "run", backbones)
    out = import_release(checkpoint, root / "pretrained_model", unnorm_key="libero_spatial_no_noops",
                         qwen_model=str(backbones.qwen), constants=TINY_CONSTANTS)
    config = PreTrainedConfig.from_pretrained(out)
    config.dtype = "float32"  # exact comparisons: no frozen weight held in bf16 on CPUs that compute in it
    return SimpleNamespace(dir=out, groups=groups, policy=JepaWamPolicy.from_pretrained(out, config=config))


def test_release_llm_keys_are_peft_wrapped_qwen(backbones):
    """The LLM layout above is what PEFT writes for their `all-linear` LoRA on Qwen2ForCausalLM."""
    qwen = tiny_qwen_config(backbones)
    lm = Qwen2ForCausalLM(Qwen2Config(**{k: getattr(qwen, k) for k in (
        "hidden_size", "intermediate_size", "num_hidden_layers", "num_attention_heads", "num_key_value_heads")},
        vocab_size=math.ceil(qwen.release_vocab / 64) * 64, tie_word_embeddings=True))
    lm = get_peft_model(lm, LoraConfig(r=TINY["lora"], lora_alpha=8, target_modules="all-linear",
                                       task_type="CAUSAL_LM"))
    assert {"llm." + k for k in lm.state_dict()} == set(release_layout(TINY, qwen)["llm_backbone"])


def test_imported_policy_carries_the_release(imported):
    policy, groups = imported.policy, imported.groups
    c = policy.config
    assert (c.chunk_size, c.n_action_steps, c.num_action_placeholders, c.lora_rank, c.lora_alpha) == (20, 20, 8, 4, 8)
    assert (c.action_expert_layers, c.action_expert_heads, c.action_expert_head_dim, c.vjepa_preset) == (2, 32, 2,
                                                                                                        "vit_tiny")
    assert c.prompt_end_of_text and c.vjepa_checkpoint is None and (c.state_dim, c.action_dim) == (8, 7)
    assert c.vlm_checkpoint == RUN_VLA["base_vlm"]  # the run's record: marks the projector frozen, never read
    assert c.unnorm_key == "libero_spatial_no_noops"
    # Their predict_action: the prompt ends `<|im_end|><|endoftext|>`, both attended.
    tok = policy.model.predictor.tokenizer
    ids, mask = policy.model.predictor.tokenize(["Go", "put the bowl on the plate"], torch.device("cpu"))
    end = tok.convert_tokens_to_ids(["<|im_end|>", "<|endoftext|>"])
    assert ids[1, -2:].tolist() == end and mask[1].all() and ids[0, mask[0].sum() - 2:mask[0].sum()].tolist() == end
    # Each weight is saved as released (V-JEPA in bf16) and loads exactly.
    with safe_open(imported.dir / "model.safetensors", "pt") as f:
        dtypes = {k: f.get_slice(k).get_dtype() for k in f.keys()}
    assert {d for k, d in dtypes.items() if k.startswith("model.encoder.")} == {"BF16"}
    assert {d for k, d in dtypes.items() if k.startswith("model.action_expert.")} == {"F32"}
    params = dict(policy.named_parameters())
    assert torch.equal(params["model.encoder.blocks.1.attn.qkv.weight"],
                       groups["vision_backbone"]["featurizer.blocks.1.attn.qkv.weight"].float())
    assert torch.equal(params["model.action_expert.action_encoder.layer2.weight"],
                       groups["action_head"]["action_encoder.W2.weight"])
    # LoRA stays unmerged and trainable, scaled alpha / r as in their PEFT wrapper; base, projector, encoder frozen.
    llm, layer = groups["llm_backbone"], f"{PEFT}model.layers.1.self_attn.v_proj."
    x = torch.randn(3, policy.model.predictor.hidden_size)
    expected = (x @ llm[layer + "base_layer.weight"].T + llm[layer + "base_layer.bias"]
                + 2.0 * x @ llm[layer + "lora_A.default.weight"].T @ llm[layer + "lora_B.default.weight"].T)
    v_proj = policy.model.predictor.llm.base_model.model.layers[1].self_attn.v_proj
    torch.testing.assert_close(v_proj(x), expected)
    trainable = {n.split(".")[1] for n, p in policy.named_parameters() if p.requires_grad}
    assert trainable == {"predictor", "transition_head", "action_expert"}
    assert all("lora_" in n for n, p in policy.model.predictor.named_parameters() if p.requires_grad)


def test_imported_processors_and_prediction(imported):
    pre = PolicyProcessorPipeline.from_pretrained(imported.dir, "policy_preprocessor.json")
    post = PolicyProcessorPipeline.from_pretrained(imported.dir, "policy_postprocessor.json",
                                                   to_transition=policy_action_to_transition,
                                                   to_output=transition_to_policy_action)
    stats = statistics()["libero_spatial_no_noops"]
    q01, q99 = (torch.tensor(stats["proprio"][q]) for q in ("q01", "q99"))
    state = (q01 + q99) / 2 + 0.1
    g = torch.Generator().manual_seed(0)
    batch = {"observation.images.image": torch.rand(1, 3, 64, 64, generator=g),
             "observation.images.image2": torch.rand(1, 3, 64, 64, generator=g),
             OBS_STATE: state[None], "task": ["Put the bowl on the plate"]}
    processed = pre(batch)
    torch.testing.assert_close(processed[OBS_STATE][0], 2 * (state - q01) / (q99 - q01) - 1)
    action = post(imported.policy.select_action(processed))
    assert action.shape == (1, 7) and torch.isfinite(action).all() and action[0, -1].item() in (-1.0, 0.0, 1.0)
    # Un-normalisation: q01/q99 on the masked dims, the gripper left alone, then their gripper command.
    a01, a99 = (torch.tensor(stats["action"][q]) for q in ("q01", "q99"))
    raw = torch.tensor([[-1.0, -0.5, 0.0, 0.5, 1.0, 0.25, 0.8], [0.1] * 6 + [0.2]])
    out = post(raw)
    torch.testing.assert_close(out[:, :6], 0.5 * (raw[:, :6] + 1) * (a99 - a01)[:6] + a01[:6])
    assert out[:, 6].tolist() == [-1.0, 1.0]  # 0.8 open -> LIBERO's -1; 0.2 closed -> +1


def test_gripper_step_matches_their_evaluator():
    g = torch.tensor([0.0, 0.2, 0.5, 0.7, 1.0, 1.3])
    action = torch.zeros(6, 7)
    action[:, -1] = g
    # invert_gripper_action(normalize_gripper_action(a, binarize=True)) = -sign(2g - 1)
    assert ReleaseGripperStep().action(action)[:, -1].tolist() == [1.0, 1.0, 0.0, -1.0, -1.0, -1.0]


def _drop(groups):
    del groups["action_head"]["model.transformer_blocks.1.attn1.to_k.weight"]


def _extra(groups):
    groups["visual_token_cosine_head"]["fc3.weight"] = torch.zeros(2, 2)


@pytest.mark.parametrize("edit, name", [(_drop, "model.action_expert.model.transformer_blocks.1.attn1.to_k.weight"),
                                        (_extra, "visual_token_cosine_head/fc3.weight")])
def test_unmapped_key_is_named(backbones, tmp_path, edit, name):
    checkpoint, _ = write_release(tmp_path / "run", backbones, edit=edit)
    with pytest.raises(ValueError, match="does not map") as err:
        import_release(checkpoint, tmp_path / "out", "libero_goal_no_noops", qwen_model=str(backbones.qwen),
                       constants=TINY_CONSTANTS)
    assert name in str(err.value)


def test_settings_come_from_the_run_and_must_fit_the_preset(backbones, tmp_path, capsys):
    checkpoint, _ = write_release(tmp_path / "run", backbones, vla={"action_horizon": 8})
    with pytest.raises(ValueError, match=r"preset 'libero_release'.*'chunk_size': \(20, 8\)"):
        import_release(checkpoint, tmp_path / "out", "libero_goal_no_noops", qwen_model=str(backbones.qwen),
                       constants=TINY_CONSTANTS)
    with pytest.raises(SystemExit) as code:  # two suites: the key must be chosen
        main([f"--checkpoint={checkpoint}", f"--output_dir={tmp_path / 'out'}", f"--qwen_model={backbones.qwen}"])
    assert code.value.code != 0 and "libero_goal_no_noops" in exit_message(code.value, capsys)


def test_config_of_the_releases_schema_imports_with_the_authors_defaults(backbones, tmp_path, caplog):
    """Their config.json as written when the release was trained: no `action_horizon` yet, and many keys this import
    does not read (their first commit's whole `VLAConfig` and `TrainConfig`)."""
    run_config = json.loads(RELEASE_SCHEMA.read_text())
    assert "action_horizon" not in run_config["vla"] and set(run_config["vla"]) - set(RUN_DEFAULTS)
    checkpoint, _ = write_release(tmp_path / "run", backbones, run_config=run_config)
    with caplog.at_level(logging.INFO, logger=release_import.__name__):
        out = import_release(checkpoint, tmp_path / "out", "libero_goal_no_noops", qwen_model=str(backbones.qwen),
                             constants=TINY_CONSTANTS)
    taken = [r.getMessage() for r in caplog.records if "authors' defaults" in r.getMessage()]
    assert len(taken) == 1 and "vla.action_horizon" in taken[0] and "action_horizon=20" in taken[0]
    c = PreTrainedConfig.from_pretrained(out)
    assert (c.chunk_size, c.num_action_placeholders, c.lora_alpha, c.lora_dropout, c.future_offset) == (20, 64, 64,
                                                                                                        0.1, 31)
    assert c.unnorm_key == "libero_goal_no_noops" and c.vlm_checkpoint == run_config["vla"]["base_vlm"]
    # V-JEPA runs as the released heads saw it, and the model card can name the source.
    assert c.vjepa_numerics == "release_bf16" and c.release_source == f"run/checkpoints/{checkpoint.name}"


@pytest.mark.parametrize("run_config, error, named", [
    ({"model": {}}, KeyError, "`vla` section"),
    ({"vla": RUN_VLA | {"action_horizon": "twenty"}}, ValueError, "vla.action_horizon = 'twenty'"),
])
def test_a_run_setting_without_default_is_named(backbones, tmp_path, run_config, error, named):
    checkpoint, _ = write_release(tmp_path / "run", backbones, run_config=run_config)
    with pytest.raises(error, match=named):
        import_release(checkpoint, tmp_path / "out", "libero_goal_no_noops", qwen_model=str(backbones.qwen),
                       constants=TINY_CONSTANTS)


def test_float32_writes_every_weight_in_fp32(backbones, tmp_path):
    checkpoint, _ = write_release(tmp_path / "run", backbones)
    out = import_release(checkpoint, tmp_path / "out", "libero_goal_no_noops", qwen_model=str(backbones.qwen),
                         constants=TINY_CONSTANTS, float32=True)
    with safe_open(out / "model.safetensors", "pt") as f:
        assert {f.get_slice(k).get_dtype() for k in f.keys() if k.startswith("model.")} == {"F32"}


def test_preprocessor_warns_once_when_the_task_is_another_suites(imported, caplog):
    """Imported with libero_spatial's statistics, evaluated on libero_goal's tasks (`lerobot-eval --env.task=...`)."""
    pre = PolicyProcessorPipeline.from_pretrained(imported.dir, "policy_preprocessor.json")
    batch = {key: torch.rand(1, 3, 64, 64) for key in ("observation.images.image", "observation.images.image2")}
    batch[OBS_STATE] = torch.zeros(1, 8)
    with caplog.at_level(logging.WARNING):
        pre(batch | {"task": ["pick up the black bowl next to the ramekin and place it on the plate"]})  # spatial
        assert not caplog.records
        for task in ("open the middle drawer of the cabinet", "put the bowl on the stove"):  # goal
            pre(batch | {"task": [task]})
    assert len(caplog.records) == 1
    message = caplog.records[0].getMessage()
    assert "libero_spatial" in message and "libero_goal" in message and "--unnorm_key=libero_goal_no_noops" in message


def exit_message(error: SystemExit, capsys) -> str:
    """What the user reads of a CLI's exit: the message it exits with, or what it printed to stderr."""
    return (error.code if isinstance(error.code, str) else capsys.readouterr().err).strip()


def test_cli_help_and_a_bad_flag(capsys):
    with pytest.raises(SystemExit) as code:
        main(["--help"])
    out = capsys.readouterr()
    assert code.value.code == 0 and "--unnorm_key" in out.out and "suite of dataset_statistics.json" in out.out
    with pytest.raises(SystemExit) as code:
        main(["--checkpoint=x.pt", "--output_dir=out", "--unorm_key=libero_goal_no_noops"])
    message = exit_message(code.value, capsys)
    assert code.value.code != 0 and "--unorm_key" in message and "\n" not in message and "Traceback" not in message


def test_full_unpickling_needs_opt_in(tmp_path):
    (tmp_path / "run" / "checkpoints").mkdir(parents=True)
    for name in ("config.json", "dataset_statistics.json"):
        (tmp_path / "run" / name).write_text(json.dumps({"vla": RUN_VLA} if name == "config.json" else statistics()))
    path = tmp_path / "run" / "checkpoints" / "step.pt"
    torch.save({"model": {}, "args": SimpleNamespace(lr=1)}, path)
    with pytest.raises(RuntimeError, match="--allow_pickle"):
        import_release(path, tmp_path / "out", "libero_goal_no_noops")


def test_full_size_release_maps_onto_the_meta_policy(backbones, tmp_path):
    """The release's exact full-size names and shapes, on the meta device: every key maps, no memory used."""
    qwen_dir = tmp_path / "qwen25"
    Qwen2Config(**QWEN25_05B).save_pretrained(qwen_dir)
    AutoTokenizer.from_pretrained(backbones.qwen).save_pretrained(qwen_dir)  # only read to build the predictor
    qwen = Qwen2Config(**QWEN25_05B)
    qwen.release_vocab = 151665  # len(Qwen2.5 tokenizer)
    layout = release_layout(FULL, qwen)
    head = layout["action_head"]
    assert (len(head), sum(math.prod(s) for s in head.values())) == (248, 533_430_791)
    vision = layout["vision_backbone"]
    assert (len(vision), sum(math.prod(s) for s in vision.values())) == (302, 304_680_960)
    lora = sum(math.prod(s) for k, s in layout["llm_backbone"].items() if ".lora_" in k)
    assert lora == 17_596_416 and layout["llm_backbone"][f"{PEFT}model.embed_tokens.weight"] == (151680, 896)
    groups = {g: {k: torch.empty(s, device="meta") for k, s in keys.items()} for g, keys in layout.items()}
    policy = build_release_policy(groups, {"vla": RUN_VLA | {"flow_gr00t_placeholder_tokens": 64, "lora_alpha": 64}},
                                  str(qwen_dir), tmp_path / "qwen")
    c = policy.config
    assert (c.lora_rank, c.lora_alpha, c.action_expert_heads, c.action_expert_head_dim, c.chunk_size) == (32, 64, 32,
                                                                                                          48, 20)
    assert (c.transition_hidden_dim, c.num_future_tokens, c.action_placeholder_token_id) == (2048, 32, 151386)
    assert policy.model.predictor.llm.get_input_embeddings().num_embeddings == 151680
    assert all(p.is_meta for p in policy.parameters())


def test_base_vlm_must_hold_the_releases_frozen_projector(backbones, tmp_path):
    checkpoint, groups = write_release(tmp_path / "run", backbones)
    base = tmp_path / "base_vlm"
    (base / "checkpoints").mkdir(parents=True)
    torch.save({"model": {"projector": groups["projector"], "llm_backbone": {}}}, base / "checkpoints" /
               "latest-checkpoint.pt")
    out = import_release(checkpoint, tmp_path / "out", "libero_goal_no_noops", base_vlm=base,
                         qwen_model=str(backbones.qwen), constants=TINY_CONSTANTS)
    assert PreTrainedConfig.from_pretrained(out).vlm_checkpoint == str(base / "checkpoints" / "latest-checkpoint.pt")
    other = {k: v + 1 for k, v in groups["projector"].items()}
    torch.save({"model": {"projector": other, "llm_backbone": {}}}, base / "checkpoints" / "latest-checkpoint.pt")
    with pytest.raises(ValueError, match="projector differs"):
        import_release(checkpoint, tmp_path / "out2", "libero_goal_no_noops", base_vlm=base,
                       qwen_model=str(backbones.qwen), constants=TINY_CONSTANTS)


def test_push_to_hub_uploads_the_whole_imported_directory(backbones, tmp_path, monkeypatch):
    import huggingface_hub

    calls = []

    class Hub:
        def create_repo(self, repo_id, exist_ok):
            calls.append(("create", repo_id, exist_ok))

        def upload_folder(self, repo_id, folder_path):
            calls.append(("upload", repo_id, sorted(p.name for p in Path(folder_path).iterdir())))

    monkeypatch.setattr(huggingface_hub, "HfApi", Hub)
    monkeypatch.setattr(release_import, "RELEASE_CONSTANTS", release_import.RELEASE_CONSTANTS | TINY_CONSTANTS)
    checkpoint, _ = write_release(tmp_path / "run", backbones)
    main([f"--checkpoint={checkpoint}", f"--output_dir={tmp_path / 'out'}", "--unnorm_key=libero_spatial_no_noops",
          f"--qwen_model={backbones.qwen}", "--preset=none", "--push_to_hub", "--repo_id=me/jepa_wam_spatial"])
    assert calls[0] == ("create", "me/jepa_wam_spatial", True)
    assert calls[1][:2] == ("upload", "me/jepa_wam_spatial")
    assert {"config.json", "model.safetensors", "qwen", "policy_preprocessor.json",
            "policy_postprocessor.json"} <= set(calls[1][2])


@pytest.mark.slow
def test_lerobot_train_fine_tunes_the_imported_policy(imported, tmp_path):
    """`lerobot-train --policy.path=<imported>`: LoRA and the DiT train; V-JEPA, Qwen's base and the projector stay."""
    data = write_dataset(tmp_path / "data", cameras=["observation.images.image", "observation.images.image2"],
                         image_size=64, state_dim=8, action_dim=7, repo_id="local/libero_toy")
    out = tmp_path / "train"
    _run([str(BIN / "lerobot-train"), f"--policy.path={imported.dir}", "--policy.device=cpu",
          "--policy.push_to_hub=false", "--policy.dtype=float32", "--dataset.repo_id=local/libero_toy",
          f"--dataset.root={data}", "--batch_size=2", "--num_workers=0", "--steps=2", "--save_freq=2",
          "--wandb.enable=false", f"--output_dir={out}"], tmp_path)
    before = load_file(imported.dir / "model.safetensors")
    after = load_file(out / "checkpoints" / "000002" / "pretrained_model" / "model.safetensors")
    assert before.keys() == after.keys()
    assert after["train_step"] == before["train_step"] + 2
    moved = {k for k in before if k.startswith("model.") and not torch.equal(before[k].float(), after[k].float())}
    frozen = [k for k in moved if ".lora_" not in k and k.split(".")[1] not in ("transition_head", "action_expert")]
    assert not frozen, f"frozen weights changed: {frozen}"
    assert any(".lora_" in k for k in moved) and any(".action_expert." in k for k in moved)
