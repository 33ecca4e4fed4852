"""MetaWorld's scripted experts rolled out through LeRobot's own env (`jepawam-demos --env.type=metaworld` or
`jepawam_metaworld`), so each recorded frame is the one `lerobot-eval` hands a policy, written in the schema of
LeRobot's hub dataset `lerobot/metaworld_mt50`: its feature names, dtypes and shapes but for the frame's size, its
fps and the instruction texts of LeRobot's env.

What the experts need that LeRobot's env leaves out, and how it is reached without a copy of the env:
- they read MetaWorld's raw 39-D observation, which `MetaworldEnv` turns into its frame and 4-D state and then
  drops: `ExpertView` keeps it as it passes through `_format_raw_obs`. The hub dataset stores it too, as
  `observation.environment_state`;
- they emit actions beyond [-1, 1] (peaks near 6, on 20-100 % of steps by task), which MetaWorld clips inside its
  step: the clipped action, the one executed, is what is recorded, so the statistics describe the action space.
Each rollout starts from its own seeded reset: the object and goal randomisation (`seeded_rand_vec`) that
`lerobot-eval` evaluates on. LeRobot's `step` resets the env unseeded once an episode succeeds; a rollout ends there.
"""

import warnings
from collections.abc import Iterator

import numpy as np
from lerobot.configs.types import FeatureType
from lerobot.envs.metaworld import TASK_NAME_TO_ID, MetaworldEnv

from lerobot_policy_jepawam.sim.metaworld import JepaWamMetaworldEnvConfig
from lerobot_policy_jepawam.sim.rendering import headless

RAW_OBS_DIM = 39
# MetaWorld's experts warn once that their actions exceed [-1, 1]; here they are clipped and recorded so.
warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high", category=UserWarning)


def hub_features(env_cfg, video: bool = False) -> dict:
    """`lerobot/metaworld_mt50`'s features (its meta/info.json), the frames at the size `env_cfg` renders."""
    image_size = next(f.shape[0] for f in env_cfg.features.values() if f.type is FeatureType.VISUAL)
    return {
        "observation.image": {"dtype": "video" if video else "image", "shape": (3, image_size, image_size),
                              "names": ["channels", "height", "width"]},
        "observation.state": {"dtype": "float32", "shape": (4,), "names": {"axes": None}},
        "observation.environment_state": {"dtype": "float32", "shape": (RAW_OBS_DIM,), "names": ["keypoints"]},
        "action": {"dtype": "float32", "shape": (4,), "names": {"axes": ["x", "y", "z", "gripper"]}},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
        "task_id": {"dtype": "int16", "shape": (1,), "names": None},
    }


class ExpertView(MetaworldEnv):
    """LeRobot's `MetaworldEnv`, keeping the raw MetaWorld observation (`raw_obs`) that its expert reads."""

    raw_obs: np.ndarray | None = None

    def _format_raw_obs(self, raw_obs: np.ndarray):
        self.raw_obs = raw_obs
        return super()._format_raw_obs(raw_obs)


def rollouts(env_cfg, task: str, seeds: list[int], dart_noise: float,
             rng: np.random.Generator) -> Iterator[tuple[list[dict], bool]]:
    """(frames, success) of one expert rollout per seed on `task`, through LeRobot's env as `env_cfg` builds it."""
    headless()
    # The config's kwargs, not the class's defaults: the class alone returns the frame without the state.
    env = ExpertView(task=task, **env_cfg.gym_kwargs)
    if isinstance(env_cfg, JepaWamMetaworldEnvConfig):
        env_cfg.set_render(env)
    task_id = np.array([TASK_NAME_TO_ID[task]], dtype=np.int16)
    try:
        for seed in seeds:
            obs, _ = env.reset(seed=seed)
            frames, success = [], False
            for _ in range(env._max_episode_steps):
                action = np.clip(env.expert_policy.get_action(env.raw_obs), -1.0, 1.0).astype(np.float32)
                frame = {"observation.image": obs["pixels"], "observation.state": obs["agent_pos"].astype(np.float32),
                         "observation.environment_state": env.raw_obs.astype(np.float32), "action": action,
                         "task_id": task_id, "task": env.task_description}
                obs, reward, terminated, truncated, info = env.step(
                    np.clip(action + rng.normal(0.0, dart_noise, 4), -1.0, 1.0) if dart_noise else action)
                success = info["is_success"]
                frames.append(frame | {"next.reward": np.array([reward], dtype=np.float32),
                                       "next.success": np.array([success])})
                if terminated or truncated:
                    break
            yield frames, success
    finally:
        env.close()
