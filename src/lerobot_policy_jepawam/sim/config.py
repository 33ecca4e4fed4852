"""`--env.type=jepawam_fetch`: the Fetch language tasks as a LeRobot EnvConfig (importing this module
registers it; the simulator itself loads only when envs are created)."""

from dataclasses import dataclass, field
from functools import partial

import gymnasium as gym
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

from lerobot_policy_jepawam.flags import switch
from lerobot_policy_jepawam.sim.tasks import (
    ACTION_DIM,
    CAMERA_NAMES,
    EPISODE_LENGTH,
    FPS,
    TASK_NAMES,
    check_perturbation,
    state_dim,
)


def split_tasks(tasks: str | None) -> list[str]:
    """`"reach, push"` -> `["reach", "push"]`: the comma lists of `--env.task`."""
    return [t.strip() for t in (tasks or "").split(",") if t.strip()]


@EnvConfig.register_subclass("jepawam_fetch")
@dataclass
class JepaWamFetchEnvConfig(EnvConfig):
    # One task, a comma list (each evaluated and reported separately), or "all" (a random task per episode).
    task: str | None = "reach"
    fps: int = FPS
    image_size: int = 128
    episode_length: int = EPISODE_LENGTH
    # Robustness evaluation, off by default: one of tasks.PERTURBATIONS at severity 1-3 (sim/perturbations.py).
    perturbation: str | None = None
    perturbation_level: int = 1
    # Appends the block's and the target's true positions to the state: a diagnostic of the action pathway
    # (can the policy act on what its state carries?), never used for the quickstart's results.
    privileged_state: bool = switch()
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self):
        for name in self.task_names:
            if name != "all" and name not in TASK_NAMES:
                raise ValueError(f"unknown `env.task` {name!r}: choose from {TASK_NAMES}, a comma list, or 'all'")
        check_perturbation(self.perturbation, self.perturbation_level)
        size = (self.image_size, self.image_size, 3)
        self.features = {f"pixels/{cam}": PolicyFeature(FeatureType.VISUAL, size) for cam in CAMERA_NAMES}
        self.features["agent_pos"] = PolicyFeature(FeatureType.STATE, (state_dim(self.privileged_state),))
        self.features[ACTION] = PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))
        self.features_map = {f"pixels/{cam}": f"{OBS_IMAGES}.{cam}" for cam in CAMERA_NAMES}
        self.features_map |= {"agent_pos": OBS_STATE, ACTION: ACTION}

    @property
    def task_names(self) -> list[str]:
        return split_tasks(self.task)

    @property
    def gym_kwargs(self) -> dict:
        return {"image_size": self.image_size, "episode_length": self.episode_length,
                "perturbation": self.perturbation, "perturbation_level": self.perturbation_level,
                "privileged_state": self.privileged_state}

    def create_envs(self, n_envs: int, use_async_envs: bool = False) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        from lerobot_policy_jepawam.sim.fetch_env import FetchLanguageEnv

        vector = gym.vector.AsyncVectorEnv if use_async_envs and n_envs > 1 else gym.vector.SyncVectorEnv
        extra = {"context": "forkserver"} if vector is gym.vector.AsyncVectorEnv else {}
        return {
            task: {0: vector([partial(FetchLanguageEnv, task=task, **self.gym_kwargs)] * n_envs,
                             autoreset_mode=gym.vector.AutoresetMode.SAME_STEP, **extra)}
            for task in self.task_names
        }
