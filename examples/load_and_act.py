"""Load a jepa_wam (or pi05_jepa) checkpoint and act: README's notebook snippet, as a script.

    python examples/load_and_act.py --path=<you>/jepa_wam_libero --dataset.repo_id=HuggingFaceVLA/libero --episode=0

`--path` is a hub id or a `pretrained_model` directory. The observations come from one episode of a LeRobotDataset
(the policy's training data by default: the paper's LIBERO), given to the policy as a robot gives them, its input
features and the instruction, one frame per control step; each action it returns is printed beside the action
recorded at that frame. On a robot, `observation` is the robot's (`lerobot.policies.utils.build_inference_frame`).
"""

from dataclasses import dataclass, field

import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import get_policy_class, make_pre_post_processors

import lerobot_policy_jepawam  # noqa: F401  registers jepa_wam, pi05_jepa and their processor steps with LeRobot
from lerobot_policy_jepawam.cli.common import DatasetPath, parse


@dataclass
class ActConfig:
    path: str  # a hub id or a pretrained_model directory
    dataset: DatasetPath = field(default_factory=lambda: DatasetPath("HuggingFaceVLA/libero"))
    episode: int = 0
    steps: int = 16  # control steps, from the episode's first frame
    device: str | None = None  # default: the checkpoint's


def main(args: list[str] | None = None) -> torch.Tensor:
    """Act as `args` (default: the command line) say -> the actions, (steps, action_dim), in the dataset's units."""
    cfg = parse(ActConfig, args)
    config = PreTrainedConfig.from_pretrained(cfg.path)
    config.device = cfg.device or config.device
    if hasattr(config, "deploy_only"):  # jepa_wam: LoRA merged, weights held for inference (no training, no saving)
        config.deploy_only = True
    policy = get_policy_class(config.type).from_pretrained(cfg.path, config=config).eval()
    # The saved processors hold the training run's device; this run's may differ.
    preprocessor, postprocessor = make_pre_post_processors(
        config, pretrained_path=cfg.path, preprocessor_overrides={"device_processor": {"device": config.device}})

    dataset = LeRobotDataset(cfg.dataset.repo_id, root=cfg.dataset.root, episodes=[cfg.episode])
    policy.reset()  # a new episode: the action queue (and jepa_wam's per-episode noise) start afresh
    actions = []
    for index in range(min(cfg.steps, len(dataset))):
        frame = dataset[index]
        observation = {key: frame[key][None] for key in config.input_features} | {"task": [frame["task"]]}
        action = postprocessor(policy.select_action(preprocessor(observation)))[0].cpu()
        print(f"step {index:3d}  action {action.numpy().round(3)}  recorded {frame['action'].numpy().round(3)}")
        actions.append(action)
    return torch.stack(actions)


if __name__ == "__main__":
    main()
