"""The authors' released JEPA-WAM policy as a jepa_wam `pretrained_model` directory (`jepawam-import`, in
`cli/import_release.py`).

The release is a Prismatic run directory, `<run>/config.json`, `<run>/dataset_statistics.json` and
`<run>/checkpoints/<step>.pt`, whose `torch.load(...)["model"]` holds five groups. Each release name maps onto
one parameter of `JepaWamPolicy` by a prefix rule; sizes come from the tensors, settings from the run's
`config.json`, where a setting it lacks takes the authors' default. A tensor no rule consumes or a parameter no
tensor fills is an error that names it. The policy is built on the meta device and takes the release's tensors
themselves, memory-mapped from the file: no random full-size weight is made, nothing is copied, and each weight is
saved in the dtype it was released in (V-JEPA in bf16).
"""

import json
import logging
import tempfile
from dataclasses import replace
from pathlib import Path

import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import Tensor
from transformers import AutoConfig, AutoTokenizer

from lerobot_policy_jepawam.models.vjepa import VJEPA_PRESETS, load_checkpoint_file
from lerobot_policy_jepawam.policies.jepa_wam.configuration_jepawam import PRESETS, JepaWamConfig
from lerobot_policy_jepawam.policies.jepa_wam.modeling_jepawam import JepaWamPolicy
from lerobot_policy_jepawam.policies.jepa_wam.processor_jepawam import make_jepa_wam_pre_post_processors
from lerobot_policy_jepawam.release.processor import ReleaseGripperStep, ReleaseSuiteCheckStep, statistics_suite

logger = logging.getLogger(__name__)

GROUPS = ("vision_backbone", "llm_backbone", "projector", "action_head", "visual_token_cosine_head")
_LLM = "llm.base_model.model."  # PEFT wrapper around their Qwen2ForCausalLM
# Release name prefix -> policy name prefix, per group (the first matching rule wins).
RULES: dict[str, list[tuple[str, str]]] = {
    "vision_backbone": [("featurizer.", "model.encoder.")],
    "projector": [("projector.", "model.predictor.projector.")],
    "llm_backbone": [(_LLM + "model.", "model.predictor.llm.base_model.model.")],
    "action_head": [
        ("model.", "model.action_expert.model."),
        ("action_encoder.W1.", "model.action_expert.action_encoder.layer1."),
        ("action_encoder.W2.", "model.action_expert.action_encoder.layer2."),
        ("action_encoder.W3.", "model.action_expert.action_encoder.layer3."),
        *((p, "model.action_expert." + p)
          for p in ("state_encoder.", "action_decoder.", "future_tokens.", "position_embedding.")),
    ],
    "visual_token_cosine_head": [("fc1.", "model.transition_head.fc1."), ("fc2.", "model.transition_head.fc2.")],
}
# Qwen's LM head (tied to the embedding table) is never read: the policy uses hidden states, not logits.
UNUSED = {"llm_backbone": (_LLM + "lm_head.weight",)}
# Our own bookkeeping buffers, not part of the release: an import starts them at step 0 and, so that it is
# reproducible, seed 0.
POLICY_ONLY = ("rng_seed", "train_step")
# Values fixed in the authors' code rather than stored in the run (`prismatic/vla/constants.py`,
# `flow_gr00t_action_head.py`): the placeholder token id and the DiT's head count and dropout.
RELEASE_CONSTANTS = {"action_placeholder_token_id": 151386, "action_expert_heads": 32, "action_expert_dropout": 0.2}
# Run `config.json` ("vla" section) -> config field. Not recoverable from the tensors (e.g. the horizon:
# the position table has 1024 rows whatever it is).
RUN_SETTINGS = {
    "action_horizon": "chunk_size", "flow_gr00t_placeholder_tokens": "num_action_placeholders",
    "lora_alpha": "lora_alpha", "lora_dropout": "lora_dropout", "fm_num_inference_timesteps": "num_inference_steps",
    "fm_num_timestep_buckets": "num_timestep_buckets", "fm_noise_beta_alpha": "flow_beta_alpha",
    "fm_noise_beta_beta": "flow_beta_beta", "fm_noise_s": "flow_time_scale", "fm_state_dropout": "state_dropout",
    "lambda_visual_token_cosine": "transition_loss_weight", "visual_token_pair_offset": "future_offset",
}
# Each run setting read, at the default the authors' loader takes where the run's config.json lacks it
# (`prismatic/models/load.py` at their published code, 537830b). The released run predates `action_horizon` (added
# in their 9f3660f with the loader's `NUM_ACTIONS_CHUNK` = 20). `visual_token_pair_offset`, which only training
# reads, takes their published `VLAConfig`'s 31 (the release's recipe; their first commit's field defaulted to 0, and
# its launcher passed 31).
RUN_DEFAULTS = {
    "action_horizon": 20, "flow_gr00t_placeholder_tokens": 64, "lora_alpha": 64, "lora_dropout": 0.1,
    "lora_target_modules": "all-linear", "fm_num_inference_timesteps": 4, "fm_num_timestep_buckets": 1000,
    "fm_noise_beta_alpha": 1.5, "fm_noise_beta_beta": 1.0, "fm_noise_s": 0.999, "fm_state_dropout": 0.5,
    "fm_add_pos_embed": True, "lambda_visual_token_cosine": 0.5, "visual_token_pair_offset": 31,
}


def load_release_groups(path: str | Path, allow_pickle: bool = False) -> dict[str, dict[str, Tensor]]:
    """`torch.load(path)["model"]`, tensors only unless `allow_pickle` (full unpickling runs arbitrary code)."""
    checkpoint = load_checkpoint_file(str(path), allow_pickle, what="release checkpoint", opt_in="pass --allow_pickle")
    groups = checkpoint.get("model") if isinstance(checkpoint, dict) else None
    if not isinstance(groups, dict) or set(groups) != set(GROUPS):
        found = sorted(groups if isinstance(groups, dict) else checkpoint if isinstance(checkpoint, dict) else [])
        raise KeyError(f"{path} is not a JEPA-WAM release checkpoint: expected `model` with groups {list(GROUPS)}, "
                       f"found {found}")
    return groups


def map_release(groups: dict[str, dict[str, Tensor]]) -> tuple[dict[str, Tensor], dict[str, str], list[str]]:
    """Release tensors under policy names, the release key ("group/key") of each, and the keys no rule consumes."""
    mapped, origin, unmapped = {}, {}, []
    for group, state in groups.items():
        for key, tensor in state.items():
            if key in UNUSED.get(group, ()):
                continue
            rule = next(((old, new) for old, new in RULES.get(group, []) if key.startswith(old)), None)
            if rule is None:
                unmapped.append(f"{group}/{key}")
            else:
                name = rule[1] + key.removeprefix(rule[0])
                mapped[name], origin[name] = tensor, f"{group}/{key}"
    return mapped, origin, unmapped


def _count(state: dict, pattern: str) -> int:
    return len({k.split(pattern)[1].split(".")[0] for k in state if pattern in k})


def run_settings(run_config: dict) -> dict:
    """The run's `vla` settings of `RUN_DEFAULTS`, each absent one at the authors' default (the defaults taken are
    logged, in one line); other keys are not read."""
    vla = run_config.get("vla")
    if not isinstance(vla, dict):
        raise KeyError("the run's config.json has no `vla` section: pass the checkpoint of an authors' run directory, "
                       "whose config.json their training script wrote")
    taken = {key: default for key, default in RUN_DEFAULTS.items() if key not in vla}
    if taken:
        logger.info("The run's config.json lacks vla.%s; taking the authors' defaults: %s", ", vla.".join(taken),
                    ", ".join(f"{key}={value!r}" for key, value in taken.items()))
    return RUN_DEFAULTS | {key: vla[key] for key in RUN_DEFAULTS if key in vla}


def release_settings(groups: dict[str, dict[str, Tensor]], run_config: dict, qwen_config,
                     constants: dict | None = None) -> dict:
    """JepaWamConfig fields of the release: sizes from the tensors, the rest from the run's `config.json`."""
    constants = RELEASE_CONSTANTS | (constants or {})
    settings = _run_fields(run_config)
    return (settings | _encoder_fields(groups) | _qwen_fields(groups["llm_backbone"], qwen_config)
            | _head_fields(groups, constants, settings["chunk_size"]))


def _encoder_fields(groups: dict[str, dict[str, Tensor]]) -> dict:
    """The V-JEPA preset whose sizes are the release encoder's."""
    vision = groups["vision_backbone"]
    d_vis, _, tubelet, patch, _ = vision["featurizer.patch_embed.proj.weight"].shape
    found = dict(embed_dim=d_vis, depth=_count(vision, "featurizer.blocks."), patch_size=patch, tubelet_size=tubelet,
                 mlp_hidden_dim=vision["featurizer.blocks.0.mlp.fc1.weight"].shape[0])
    presets = [name for name, s in VJEPA_PRESETS.items() if all(getattr(s, k) == v for k, v in found.items())]
    if not presets:
        raise ValueError(f"the release's V-JEPA encoder {found} matches no `vjepa_preset` of {sorted(VJEPA_PRESETS)}")
    cosine = groups["visual_token_cosine_head"]
    if cosine["fc2.weight"].shape[0] != d_vis:
        raise ValueError(f"the release's visual-token head predicts {cosine['fc2.weight'].shape[0]}-D targets, not "
                         f"V-JEPA's {d_vis}-D: its projector-target variant is not supported")
    return dict(vjepa_preset=presets[0], transition_hidden_dim=cosine["fc1.weight"].shape[0])


def _qwen_fields(llm: dict[str, Tensor], qwen_config) -> dict:
    """The LoRA rank and vocabulary of the release's Qwen, which must be `qwen_config`'s model under LoRA."""
    layer = _LLM + "model.layers.0."
    vocab, d_llm = llm[_LLM + "model.embed_tokens.weight"].shape
    expected = dict(hidden_size=d_llm, num_hidden_layers=_count(llm, _LLM + "model.layers."),
                    intermediate_size=llm[layer + "mlp.gate_proj.base_layer.weight"].shape[0])
    actual = {k: getattr(qwen_config, k) for k in expected}
    kv_rows = llm[layer + "self_attn.k_proj.base_layer.weight"].shape[0]
    head_dim = getattr(qwen_config, "head_dim", None) or qwen_config.hidden_size // qwen_config.num_attention_heads
    if actual != expected or kv_rows != qwen_config.num_key_value_heads * head_dim:
        raise ValueError(f"`--qwen_model` {actual} (k/v width {qwen_config.num_key_value_heads * head_dim}) is not "
                         f"the release's Qwen {expected} (k/v width {kv_rows}): pass the Qwen it was trained from")
    if not any(".lora_A." in k for k in llm):
        raise ValueError("the release's `llm_backbone` has no LoRA tensors (`lora_A`/`lora_B`): merged checkpoints "
                         "are not supported, since LoRA must stay trainable")
    return dict(vocab_size=vocab, lora_rank=llm[layer + "self_attn.q_proj.lora_A.default.weight"].shape[0])


def _run_fields(run_config: dict) -> dict:
    """The fields `RUN_SETTINGS` takes from the run's `vla` settings, each as its field's type."""
    vla = run_settings(run_config)
    if vla["lora_target_modules"] != "all-linear" or not vla["fm_add_pos_embed"]:
        raise ValueError("the release was trained with LoRA targets other than 'all-linear' or without the DiT's "
                         "action position embedding; this port supports neither")
    settings = {}
    for key, field in RUN_SETTINGS.items():
        kind = type(JepaWamConfig.__dataclass_fields__[field].default)
        try:
            settings[field] = kind(vla[key])
        except (TypeError, ValueError) as err:
            raise ValueError(f"the run's config.json has vla.{key} = {vla[key]!r}, not a {kind.__name__}") from err
    return settings


def _head_fields(groups: dict[str, dict[str, Tensor]], constants: dict, chunk_size: int) -> dict:
    """The DiT action expert's sizes, the state and action dims, and the constants the tensors cannot tell."""
    head = groups["action_head"]
    inner = head["model.transformer_blocks.0.attn1.to_q.weight"].shape[0]
    if inner % constants["action_expert_heads"]:
        raise ValueError(f"the release's DiT width {inner} is not a multiple of "
                         f"{constants['action_expert_heads']} heads")
    position_rows = head["position_embedding.weight"].shape[0]
    if position_rows != max(1024, chunk_size):
        raise ValueError(f"the release's action position table has {position_rows} rows; this port builds "
                         f"max(1024, horizon) = {max(1024, chunk_size)}")
    return dict(
        action_placeholder_token_id=constants["action_placeholder_token_id"],
        action_expert_layers=_count(head, "model.transformer_blocks."),
        action_expert_heads=constants["action_expert_heads"],
        action_expert_head_dim=inner // constants["action_expert_heads"],
        action_expert_dropout=constants["action_expert_dropout"],
        action_expert_hidden_size=head["model.proj_out_2.weight"].shape[0],
        num_future_tokens=head["future_tokens.weight"].shape[0],
        state_dim=head["state_encoder.layer1.weight"].shape[1], action_dim=head["action_encoder.W1.weight"].shape[1],
    )


def release_stats(statistics: dict, unnorm_key: str | None) -> tuple[str, dict[str, dict[str, Tensor]]]:
    """One suite of `dataset_statistics.json` as LeRobot QUANTILES stats. Dims the release leaves unnormalised
    (`mask` False: the gripper) get q01 = -1, q99 = 1, where QUANTILES computes 2(x + 1)/2 - 1 = x."""
    if unnorm_key is None:
        if len(statistics) != 1:
            raise ValueError(f"dataset_statistics.json holds {sorted(statistics)}: choose one with --unnorm_key "
                             "(the authors evaluate each suite with `<suite>_no_noops`)")
        unnorm_key = next(iter(statistics))
    elif unnorm_key not in statistics:
        raise ValueError(f"--unnorm_key {unnorm_key!r} is not in dataset_statistics.json: choose from "
                         f"{sorted(statistics)}")

    def quantiles(part: str) -> dict[str, Tensor]:
        entry = statistics[unnorm_key].get(part, {})
        if not {"q01", "q99"} <= set(entry):
            raise KeyError(f"dataset_statistics.json lacks {unnorm_key}.{part}.q01/q99, which the release's "
                           "normalisation needs: pass the run's own dataset_statistics.json")
        q01, q99 = (torch.tensor(entry[q], dtype=torch.float32) for q in ("q01", "q99"))
        mask = torch.tensor(entry.get("mask", [True] * len(q01)), dtype=torch.bool)
        return {"q01": torch.where(mask, q01, -1.0), "q99": torch.where(mask, q99, 1.0)}

    return unnorm_key, {OBS_STATE: quantiles("proprio"), ACTION: quantiles("action")}


def release_config(settings: dict, preset: str | None, qwen_model: str, vlm_checkpoint: str | None,
                   unnorm_key: str | None = None) -> JepaWamConfig:
    settings = dict(settings)
    state_dim, action_dim, _ = settings.pop("state_dim"), settings.pop("action_dim"), settings.pop("vocab_size")
    settings["n_action_steps"] = settings["chunk_size"]  # their evaluator executes the whole chunk open loop
    if preset is not None:
        if preset not in PRESETS:
            raise ValueError(f"unknown --preset {preset!r}; choose one of {sorted(PRESETS)}")
        clash = {k: (v, settings[k]) for k, v in PRESETS[preset].items() if k in settings and settings[k] != v}
        if clash:
            raise ValueError(f"the release does not fit preset {preset!r}: {{field: (preset, release)}} = {clash}")
    size = VJEPA_PRESETS[settings["vjepa_preset"]].img_size
    cameras = JepaWamConfig.__dataclass_fields__["camera_keys"].default_factory()  # agentview, then wrist
    return JepaWamConfig(
        preset=preset, **settings, unnorm_key=unnorm_key, vjepa_checkpoint=None, qwen_model=qwen_model,
        vlm_checkpoint=vlm_checkpoint, use_lora=True, prompt_end_of_text=True, push_to_hub=False,
        vjepa_numerics="release_bf16",  # the released heads were trained and evaluated on features made so
        input_features={**{cam: PolicyFeature(FeatureType.VISUAL, (3, size, size)) for cam in cameras},
                        OBS_STATE: PolicyFeature(FeatureType.STATE, (state_dim,))},
        output_features={ACTION: PolicyFeature(FeatureType.ACTION, (action_dim,))},
    )


def fill_policy(policy, groups: dict[str, dict[str, Tensor]], float32: bool = False) -> None:
    """Make every release tensor its parameter (as released, or in fp32 with `float32`); any tensor or parameter left
    over is one error naming it."""
    mapped, origin, unmapped = map_release(groups)
    state = policy.state_dict()
    expected = {k: v for k, v in state.items() if k not in POLICY_ONLY}
    unmapped += sorted(origin[k] for k in set(mapped) - set(expected))
    missing = sorted(set(expected) - set(mapped))
    wrong = [(origin[k], tuple(mapped[k].shape), tuple(expected[k].shape))
             for k in sorted(set(mapped) & set(expected)) if mapped[k].shape != expected[k].shape]
    if unmapped or missing or wrong:
        raise ValueError(f"the release does not map onto the policy: release keys without a policy parameter "
                         f"{unmapped}, policy parameters without a release tensor {missing}, "
                         f"(key, release shape, policy shape) mismatches {wrong}")
    if float32:
        mapped = {k: v.float() for k, v in mapped.items()}
    mapped |= {k: torch.zeros_like(state[k], device="cpu") for k in POLICY_ONLY}
    policy.load_state_dict(mapped, assign=True)


def build_release_policy(groups: dict[str, dict[str, Tensor]], run_config: dict, qwen_model: str, qwen_dir: Path,
                         preset: str | None = "libero_release", vlm_checkpoint: str | None = None,
                         constants: dict | None = None, unnorm_key: str | None = None,
                         float32: bool = False) -> JepaWamPolicy:
    """The release as a `JepaWamPolicy` to save: its weights are the release's tensors (meta ones leave it on the meta
    device, which checks the mapping without memory); its non-persistent buffers stay on the meta device, so it runs
    once saved and loaded. Qwen's config (with the release's vocabulary size) and tokenizer are written to
    `qwen_dir`."""
    qwen_config = AutoConfig.from_pretrained(qwen_model)
    settings = release_settings(groups, run_config, qwen_config, constants)
    config = release_config(settings, preset, qwen_model, vlm_checkpoint, unnorm_key)
    if float32:  # an fp32 encoder runs fp32 numerics
        config = replace(config, vjepa_numerics="fp32")
    # Prismatic trims the embedding table to len(tokenizer) rounded up to 64 (151680 rows).
    qwen_config.vocab_size = settings["vocab_size"]
    qwen_config.save_pretrained(qwen_dir)
    AutoTokenizer.from_pretrained(qwen_model).save_pretrained(qwen_dir)
    with torch.device("meta"):  # built as fp32, so that no layer is cast: each keeps the release's tensor
        policy = JepaWamPolicy(replace(config, dtype="float32", device="cpu"), from_checkpoint_dir=str(qwen_dir))
    policy.config = config
    fill_policy(policy, groups, float32)
    return policy


def base_vlm_checkpoint(base_vlm: str | Path, groups: dict[str, dict[str, Tensor]]) -> str:
    """The base VLM's checkpoint, after checking that the release kept its (frozen) projector."""
    path = Path(base_vlm)
    path = path / "checkpoints" / "latest-checkpoint.pt" if path.is_dir() else path
    base = torch.load(path, map_location="cpu", weights_only=True, mmap=True)["model"]["projector"]
    release = groups["projector"]
    if set(base) != set(release) or any(not torch.equal(base[k], release[k].to(base[k].dtype)) for k in base):
        raise ValueError(f"the release's projector differs from the base VLM's in {path}: it was trained from "
                         "another base VLM")
    return str(path)


def import_release(checkpoint: str | Path, output_dir: str | Path, unnorm_key: str | None = None,
                   base_vlm: str | Path | None = None, qwen_model: str = "Qwen/Qwen2.5-0.5B",
                   preset: str | None = "libero_release", allow_pickle: bool = False,
                   constants: dict | None = None, float32: bool = False) -> Path:
    checkpoint, output_dir = Path(checkpoint), Path(output_dir)
    run = checkpoint.parent.parent
    files = [run / "config.json", run / "dataset_statistics.json"]
    if not checkpoint.is_file() or not all(f.is_file() for f in files):
        found = [str(f) for f in [checkpoint, *files] if f.exists()]
        raise FileNotFoundError(f"expected the release's run directory: {checkpoint} and, two levels up, "
                                f"{[f.name for f in files]} (found {found})")
    run_config, statistics = (json.loads(f.read_text()) for f in files)
    key, stats = release_stats(statistics, unnorm_key)
    logger.info("Reading %s", checkpoint)
    groups = load_release_groups(checkpoint, allow_pickle)
    # The projector was frozen from the base VLM; the policy freezes it too when `vlm_checkpoint` is set, which a
    # restored checkpoint never reads. Without --base_vlm the run's own record of it is kept.
    vlm = base_vlm_checkpoint(base_vlm, groups) if base_vlm else run_config.get("vla", {}).get("base_vlm")
    with tempfile.TemporaryDirectory() as qwen_dir:
        policy = build_release_policy(groups, run_config, qwen_model, Path(qwen_dir), preset, vlm, constants, key,
                                      float32)
        policy.config.release_source = f"{run.name}/checkpoints/{checkpoint.name}"  # named on its model card
        policy.save_pretrained(output_dir)
    preprocessor, postprocessor = make_jepa_wam_pre_post_processors(policy.config, stats)
    suite = statistics_suite(key)
    if suite:
        preprocessor.steps.append(ReleaseSuiteCheckStep(key))
    steps = postprocessor.steps
    steps.insert(next(i for i, s in enumerate(steps) if type(s).__name__ == "UnnormalizerProcessorStep") + 1,
                 ReleaseGripperStep())
    preprocessor.save_pretrained(output_dir)
    postprocessor.save_pretrained(output_dir)
    logger.info("Wrote %s (statistics %r, horizon %d)", output_dir, key, policy.config.chunk_size)
    if suite:
        size = policy.config.image_size
        logger.info("Evaluate it with: lerobot-eval --policy.path=%s --env.type=libero --env.task=%s "
                    "--env.observation_height=%d --env.observation_width=%d", output_dir, suite, size, size)
    return output_dir

