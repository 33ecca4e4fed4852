"""The imported release acts as the authors' own code does (fixture: `artifacts/make_release_fixture.py`).

Their evaluator's first chunk of a LIBERO episode (`_run_episode`: `_prepare_observation`, the real
`OpenVLA.predict_action`, `_process_action`) against LeRobot's `LiberoProcessorStep` + our processors +
`JepaWamPolicy` with the same noise, all fp32: from their raw observation, and from LeRobot's own LIBERO env
(`--env.type=libero`) at the same simulator state. Their V-JEPA image and two-frame paths and cosine head against ours
on the same weights. And `lerobot-eval` runs the imported release on LIBERO, offline. Apart: their V-JEPA in bf16 under
CUDA autocast's casts, as their release ran it, against ours with `vjepa_numerics="release_bf16"`.
"""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import BIN, _run, assert_render_close
from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs.configs import LiberoEnv as LiberoEnvConfig
from lerobot.envs.factory import make_env, make_env_pre_post_processors
from lerobot.envs.utils import preprocess_observation
from lerobot.processor import PolicyProcessorPipeline
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
from lerobot.processor.env_processor import LiberoProcessorStep
from safetensors import safe_open

from lerobot_policy_jepawam.models.representation import encode_current, joint_target
from lerobot_policy_jepawam.models.vjepa import VJEPA_NUMERICS, VJEPAEncoder, VJEPASpec, preprocess
from lerobot_policy_jepawam.policies.jepa_wam import processor_jepawam  # noqa: F401  (registers its steps)
from lerobot_policy_jepawam.policies.jepa_wam.modeling_jepawam import JepaWamPolicy, camera_frames
from lerobot_policy_jepawam.release.importer import import_release

FIXTURE = Path(__file__).parent / "artifacts" / "release_tiny"
RELEASE_BF16 = Path(__file__).parent / "artifacts" / "vjepa_release_bf16.safetensors"
TOL = dict(atol=1e-4, rtol=1e-4)
# The fixture's state lies partly outside q01/q99, where the authors clamp the normalised proprio to [-1, 1], as the
# default jepa_wam preprocessor does (`jepa_wam_clamp_state`), which the import reuses.


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    with safe_open(FIXTURE / "expected.safetensors", "pt") as f:
        expected, task = {k: f.get_tensor(k) for k in f.keys()}, f.metadata()["task"]
    checkpoint = next((FIXTURE / "run" / "checkpoints").glob("*.pt"))
    out = import_release(checkpoint, tmp_path_factory.mktemp("imported") / "pretrained_model",
                         qwen_model=str(FIXTURE / "qwen"), constants={"action_placeholder_token_id": 100})
    config = PreTrainedConfig.from_pretrained(out)
    config.dtype, config.vjepa_numerics = "float32", "fp32"  # as their fixture ran
    policy = JepaWamPolicy.from_pretrained(out, config=config)
    pre = PolicyProcessorPipeline.from_pretrained(out, "policy_preprocessor.json")
    post = PolicyProcessorPipeline.from_pretrained(out, "policy_postprocessor.json",
                                                   to_transition=policy_action_to_transition,
                                                   to_output=transition_to_policy_action)
    # What LeRobot's LIBERO env hands over: raw renders as float CHW in [0, 1], the robot state unflattened.
    raw = {"observation.images.image": expected["agentview_image"],
           "observation.images.image2": expected["robot0_eye_in_hand_image"]}
    obs = {k: v.permute(2, 0, 1)[None].float() / 255 for k, v in raw.items()}
    obs["observation.robot_state"] = {"eef": {"pos": expected["robot0_eef_pos"][None].float(),
                                              "quat": expected["robot0_eef_quat"][None].float()},
                                      "gripper": {"qpos": expected["robot0_gripper_qpos"][None].float()}}
    batch = pre(LiberoProcessorStep().observation(obs) | {"task": [task]})
    return policy, post, batch, expected, out


def _env_actions(policy, post, batch, noise):
    chunk = policy.predict_action_chunk(batch, noise=noise)
    return torch.stack([post(chunk[:, i])[0] for i in range(chunk.shape[1])])


def test_env_actions_match_their_pipeline(release):
    policy, post, batch, expected, _ = release
    torch.testing.assert_close(batch["observation.state"][0], expected["normalized_state"], **TOL)
    torch.testing.assert_close(_env_actions(policy, post, batch, expected["noise"]), expected["env_actions"].float(),
                               **TOL)


def _libero_env(image_size: int) -> tuple[LiberoEnvConfig, object, dict]:
    with safe_open(FIXTURE / "expected.safetensors", "pt") as f:
        where = f.metadata()
    cfg = LiberoEnvConfig(task=where["suite"], task_ids=[int(where["task_id"])], observation_height=image_size,
                          observation_width=image_size)
    return cfg, make_env(cfg, n_envs=1)[where["suite"]][int(where["task_id"])], where


def test_lerobot_libero_env_gives_their_observation_and_actions(release):
    """One simulator state: LeRobot's env + env processor + ours against their `get_libero_env` + `_run_episode`."""
    policy, post, _, expected, imported = release
    cfg, env, where = _libero_env(expected["agentview_image"].shape[0])
    assert where["init_state"] == "0"  # LeRobot's first episode of a task starts from the suite's initial state 0
    raw, _ = env.reset(seed=[0])  # their `get_libero_env` seeds with 0
    env.close()
    for key, their_key in (("image", "agentview_image"), ("image2", "robot0_eye_in_hand_image")):
        ours, theirs = raw["pixels"][key][0], expected[their_key].numpy()
        assert_render_close(ours, theirs, key)
        ours[...] = theirs  # so what follows compares the processing of identical pixels
    for key, value in (("eef", "pos"), ("eef", "quat"), ("gripper", "qpos")):
        np.testing.assert_allclose(raw["robot_state"][key][value][0], expected[f"robot0_{key}_{value}"], atol=1e-12)

    env_pre, _ = make_env_pre_post_processors(env_cfg=cfg, policy_cfg=policy.config)
    pre = PolicyProcessorPipeline.from_pretrained(imported, "policy_preprocessor.json")
    batch = pre(env_pre(preprocess_observation(raw) | {"task": [where["task"]]}))  # as lerobot-eval's rollout
    images, _ = camera_frames(policy.config, batch)
    torch.testing.assert_close(preprocess(images, policy.config.image_size)[0], expected["pixels"], **TOL)
    torch.testing.assert_close(batch["observation.state"][0], expected["normalized_state"], **TOL)
    torch.testing.assert_close(_env_actions(policy, post, batch, expected["noise"]), expected["env_actions"].float(),
                               **TOL)


@pytest.mark.slow
def test_lerobot_eval_runs_the_imported_release_on_libero(release, tmp_path):
    _, _, _, expected, imported = release
    size = expected["agentview_image"].shape[0]
    out = tmp_path / "eval"
    log = _run([str(BIN / "lerobot-eval"), f"--policy.path={imported}", "--policy.device=cpu", "--env.type=libero",
                "--env.task=libero_spatial", "--env.task_ids=[0]", f"--env.observation_height={size}",
                f"--env.observation_width={size}", "--env.episode_length=30", "--eval.n_episodes=1",
                "--eval.batch_size=1", f"--output_dir={out}"], tmp_path)
    assert "macro file" not in log  # robosuite's notice is quieted
    info = json.loads((out / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1
    assert (out / "videos" / "libero_spatial_0" / "eval_episode_0.mp4").stat().st_size > 0


def test_placeholder_states_match(release):
    policy, _, batch, expected, _ = release
    images, _ = camera_frames(policy.config, batch)
    with torch.no_grad():
        _, c_t, _ = policy.model.condition(encode_current(policy.model.encoder, images), batch["task"])
    torch.testing.assert_close(c_t[0], expected["placeholder_states"], **TOL)


def test_vjepa_image_and_target_paths_and_cosine_head_match(release):
    policy, _, batch, expected, _ = release
    images, _ = camera_frames(policy.config, batch)
    with torch.no_grad():
        z_t = encode_current(policy.model.encoder, images)
        target = joint_target(policy.model.encoder, images, torch.flip(images, dims=[-1]))
        cosine = policy.model.transition_head(expected["cosine_input"])
    torch.testing.assert_close(z_t[0], expected["image_features"], **TOL)
    torch.testing.assert_close(target[0], expected["target_features"], **TOL)
    torch.testing.assert_close(cosine, expected["cosine_prediction"], **TOL)


def test_release_bf16_numerics_give_their_bf16_encoder_tokens():
    """Fixture: `artifacts/make_vjepa_release_bf16.py`, at ViT-L's head_dim and token grid, made on a CPU with AVX-512
    BF16, where `release_bf16` gives their tokens to the bit. A CPU without it emulates bf16 matmuls with another
    rounding (an AVX2 EPYC: 0.01 % of the tokens more than two bf16 steps off, 4-16x less error than fp32), so the
    test asks for that share, which `fp32` (1.2-1.5 % of them off, by up to 0.03) misses."""
    with safe_open(RELEASE_BF16, "pt") as f:
        saved, spec = {k: f.get_tensor(k) for k in f.keys()}, VJEPASpec(**{k: int(v) for k, v in f.metadata().items()})
    weights = {k.removeprefix("weights."): v for k, v in saved.items() if k.startswith("weights.")}
    frames = saved["frames"].float()  # (T=2, 3, H, W), bf16 values
    for numerics in VJEPA_NUMERICS:
        encoder = VJEPAEncoder(spec, numerics).eval()
        encoder.load_state_dict(weights)
        with torch.no_grad():
            image, clip = encoder(frames[:1].transpose(0, 1)[None]), encoder(frames.transpose(0, 1)[None])
        for ours, theirs in ((image[0], saved["image_tokens"]), (clip[0], saved["clip_tokens"])):
            off = (ours - theirs).abs() > 2**-7 * (1 + theirs.abs())  # two bf16 steps
            if numerics == "release_bf16":
                assert off.float().mean() <= 1e-3, f"{off.sum()} of {off.numel()} tokens off"
            else:
                assert off.float().mean() >= 5e-3
