"""A minimal two-camera gymnasium env registered as a LeRobot EnvConfig, for eval tests only.

The task is to drive a 6-D state toward a goal given by the instruction; success when it is close.
"""

from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig

SIZE, STATE_DIM, ACTION_DIM = 48, 6, 4
TASK = "pick up the red block"


class ToyEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, episode_length: int = 6, **_):
        self.task = self.task_description = TASK
        self._max_episode_steps = episode_length
        self.observation_space = gym.spaces.Dict({
            "pixels": gym.spaces.Dict({cam: gym.spaces.Box(0, 255, (SIZE, SIZE, 3), np.uint8)
                                      for cam in ("front", "wrist")}),
            "agent_pos": gym.spaces.Box(-np.inf, np.inf, (STATE_DIM,), np.float32),
        })
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)

    def _obs(self):
        shade = np.uint8(np.clip(128 + 60 * self.state[0], 0, 255))
        frame = np.full((SIZE, SIZE, 3), shade, np.uint8)
        return {"pixels": {"front": frame, "wrist": frame[::-1].copy()}, "agent_pos": self.state.copy()}

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.state = self.np_random.uniform(-1, 1, STATE_DIM).astype(np.float32)
        self.t = 0
        return self._obs(), {"is_success": False}

    def step(self, action):
        self.state[:ACTION_DIM] += 0.1 * np.asarray(action, np.float32)
        self.t += 1
        success = bool(np.abs(self.state).max() < 0.1)
        return self._obs(), float(success), success, self.t >= self._max_episode_steps, {"is_success": success}

    def render(self):
        return self._obs()["pixels"]["front"]


gym.register(id="gym_jepawam_toy/reach", entry_point=ToyEnv)


@EnvConfig.register_subclass("jepawam_toy")
@dataclass
class ToyEnvConfig(EnvConfig):
    task: str | None = "reach"
    fps: int = 10
    episode_length: int = 6
    features: dict[str, PolicyFeature] = field(default_factory=lambda: {
        "action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,)),
        "pixels/front": PolicyFeature(FeatureType.VISUAL, (SIZE, SIZE, 3)),
        "pixels/wrist": PolicyFeature(FeatureType.VISUAL, (SIZE, SIZE, 3)),
        "agent_pos": PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
    })
    features_map: dict[str, str] = field(default_factory=lambda: {
        "action": "action",
        "pixels/front": "observation.images.front",
        "pixels/wrist": "observation.images.wrist",
        "agent_pos": "observation.state",
    })

    @property
    def gym_kwargs(self) -> dict:
        return {"episode_length": self.episode_length}
