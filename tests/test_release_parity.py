"""The imported release acts as the authors' own code does (fixture: `artifacts/make_release_fixture.py`).

Their `OpenVLA.predict_action` on one raw LIBERO-style observation, with their `_prepare_observation` and
`_process_action`, against LeRobot's `LiberoProcessorStep` + our processors + `JepaWamPolicy` with the same noise,
all fp32; and their V-JEPA image and two-frame paths and cosine head against ours on the same weights.
"""

from pathlib import Path

import pytest
import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.processor import PolicyProcessorPipeline
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
from lerobot.processor.env_processor import LiberoProcessorStep
from safetensors import safe_open

from lerobot_policy_jepawam import processor_jepawam  # noqa: F401  (registers its steps)
from lerobot_policy_jepawam.modeling_jepawam import JepaWamPolicy, camera_frames
from lerobot_policy_jepawam.release_import import import_release
from lerobot_policy_jepawam.representation import encode_current, joint_target

FIXTURE = Path(__file__).parent / "artifacts" / "release_tiny"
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
    config.dtype = "float32"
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
    return policy, post, batch, expected


def test_env_actions_match_their_pipeline(release):
    policy, post, batch, expected = release
    torch.testing.assert_close(batch["observation.state"][0], expected["normalized_state"], **TOL)
    chunk = policy.predict_action_chunk(batch, noise=expected["noise"])
    actions = torch.stack([post(chunk[:, i])[0] for i in range(chunk.shape[1])])
    torch.testing.assert_close(actions, expected["env_actions"].float(), **TOL)


def test_placeholder_states_match(release):
    policy, _, batch, expected = release
    images, _ = camera_frames(policy.config, batch)
    with torch.no_grad():
        _, c_t, _ = policy.model.condition(encode_current(policy.model.encoder, images), batch["task"])
    torch.testing.assert_close(c_t[0], expected["placeholder_states"], **TOL)


def test_vjepa_image_and_target_paths_and_cosine_head_match(release):
    policy, _, batch, expected = release
    images, _ = camera_frames(policy.config, batch)
    with torch.no_grad():
        z_t = encode_current(policy.model.encoder, images)
        target = joint_target(policy.model.encoder, images, torch.flip(images, dims=[-1]))
        cosine = policy.model.transition_head(expected["cosine_input"])
    torch.testing.assert_close(z_t[0], expected["image_features"], **TOL)
    torch.testing.assert_close(target[0], expected["target_features"], **TOL)
    torch.testing.assert_close(cosine, expected["cosine_prediction"], **TOL)
