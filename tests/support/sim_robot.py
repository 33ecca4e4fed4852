"""The embedded Fetch env behind LeRobot's `Robot` interface, so that lerobot-rollout (its RTC engine, strategies
and feature plumbing) runs against the simulator where a robot would be connected."""

import numpy as np

from lerobot_policy_jepawam.sim.tasks import CAMERA_NAMES, STATE_DIM

ACTION_NAMES = ("dx.vel", "dy.vel", "dz.vel", "gripper.pos")  # lerobot-rollout routes only `.pos`/`.vel` keys
STATE_NAMES = tuple(f"proprio{i}.pos" for i in range(STATE_DIM))


class FetchSimRobot:
    name = robot_type = "jepawam_fetch_sim"
    cameras: dict = {}

    def __init__(self, task: str = "reach", image_size: int = 48, seed: int = 0):
        from lerobot_policy_jepawam.sim.fetch_env import FetchLanguageEnv

        self.image_size = image_size
        self.env = FetchLanguageEnv(task, image_size=image_size, episode_length=10**9)
        self.obs, _ = self.env.reset(seed=seed)
        self.sent: list[np.ndarray] = []
        self.is_connected = False

    @property
    def observation_features(self) -> dict:
        cameras = {cam: (self.image_size, self.image_size, 3) for cam in CAMERA_NAMES}
        return {name: float for name in STATE_NAMES} | cameras

    @property
    def action_features(self) -> dict:
        return {name: float for name in ACTION_NAMES}

    def connect(self) -> None:
        self.is_connected = True

    def disconnect(self) -> None:
        self.is_connected = False
        self.env.close()

    def get_observation(self) -> dict:
        state = {name: float(v) for name, v in zip(STATE_NAMES, self.obs["agent_pos"], strict=True)}
        return state | dict(self.obs["pixels"])

    def send_action(self, action: dict) -> dict:
        if set(action) != set(ACTION_NAMES):  # lerobot-rollout's return-to-initial-pose sends state keys
            return action
        command = np.array([action[name] for name in ACTION_NAMES], dtype=np.float32)
        self.obs, *_ = self.env.step(command)
        self.sent.append(command)
        return action
