"""A language-conditioned, two-camera MuJoCo task on gymnasium-robotics' Fetch arm.

Three tasks share one env type; each has an English instruction, and with `task="all"` a rollout draws
its task at random, so a multi-task policy must read the instruction to know which goal test applies.
The two fixed cameras look at the table from the front and from the side (the stock head and gripper
cameras see little of it at the default pose). Rendering uses the fast settings that keep software
OpenGL at a few ms per view: no multisampling, shadows or reflections. The goal marker is drawn twice its
stock radius (a visual change only) so that it spans a few pixels at ~100 px. `perturbation` (off by default)
applies one of LIBERO-Plus's seven robustness dimensions (sim/perturbations.py).
"""

import importlib

from lerobot_policy_jepawam.sim.rendering import headless

headless()  # before the mujoco import below, which reads the GL backend once

import farama_notifications
import gymnasium as gym
import mujoco
import numpy as np

# gymnasium-robotics 1.4.2 prints a notice about its Adroit envs' rewards on import; these tasks use only Fetch.
farama_notifications.notifications.pop("gymnasium_robotics", None)

from lerobot_policy_jepawam.sim.perturbations import Perturbation
from lerobot_policy_jepawam.sim.tasks import ACTION_DIM, CAMERA_NAMES, EPISODE_LENGTH, FPS, TASKS, state_dim

CAMERAS = {  # name: (azimuth, elevation, distance) around the table centre, in CAMERA_NAMES order
    "front": (180.0, -45.0, 0.85),
    "side": (90.0, -45.0, 0.9),
}
assert tuple(CAMERAS) == CAMERA_NAMES
LOOKAT = (1.3, 0.75, 0.45)


def scene_class(task: str) -> type:
    """The gymnasium-robotics env of `task`'s scene."""
    module, name = TASKS[task].scene.rsplit(".", 1)
    return getattr(importlib.import_module(f"gymnasium_robotics.envs.fetch.{module}"), name)


def free_camera(pose: tuple[float, float, float]) -> mujoco.MjvCamera:
    """A MuJoCo free camera at `pose` (azimuth, elevation, distance) around LOOKAT."""
    azimuth, elevation, distance = pose
    camera = mujoco.MjvCamera()
    camera.type = mujoco.mjtCamera.mjCAMERA_FREE
    camera.lookat[:], camera.azimuth, camera.elevation, camera.distance = LOOKAT, azimuth, elevation, distance
    return camera


class FetchLanguageEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": FPS}

    def __init__(self, task: str = "reach", image_size: int = 128, episode_length: int = EPISODE_LENGTH,
                 perturbation: str | None = None, perturbation_level: int = 1, privileged_state: bool = False):
        if task != "all" and task not in TASKS:
            raise ValueError(f"unknown task {task!r}: choose one of {sorted(TASKS)} or 'all'")
        self.task_choice = task
        self.image_size = image_size
        self._max_episode_steps = episode_length
        self.privileged = privileged_state
        self._sims: dict = {}
        self._renderers: dict[str, mujoco.Renderer] = {}
        self.perturbation = Perturbation(perturbation, perturbation_level) if perturbation else None
        self.default_camera_poses = self.camera_poses = dict(CAMERAS)
        self.observation_space = gym.spaces.Dict({
            "pixels": gym.spaces.Dict({
                cam: gym.spaces.Box(0, 255, (image_size, image_size, 3), np.uint8) for cam in CAMERAS
            }),
            "agent_pos": gym.spaces.Box(-np.inf, np.inf, (state_dim(privileged_state),), np.float64),
        })
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
        self._select(task if task != "all" else "reach")

    def _select(self, task: str) -> None:
        if task not in self._sims:
            scene = scene_class(task)
            sim = self.perturbation.make_sim(scene) if self.perturbation else scene()
            target = mujoco.mj_name2id(sim.model, mujoco.mjtObj.mjOBJ_SITE, "target0")
            sim.model.site_size[target] *= 2.0
            sim.model.vis.quality.offsamples = 0
            self._sims[task] = sim
            self._renderers[task] = mujoco.Renderer(sim.model, self.image_size, self.image_size)
        self.current = task
        self.sim = self._sims[task]
        self.task = self.task_description = TASKS[task].instruction

    # --- gym API -------------------------------------------------------------------------------

    def reset(self, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if self.task_choice == "all":
            self._select(list(TASKS)[int(self.np_random.integers(len(TASKS)))])
        seed = int(self.np_random.integers(2**31))
        self._last, _ = self.sim.reset(seed=seed)
        self.steps = 0
        if self.perturbation:
            self._last = self.perturbation.reset(self, seed)
        return self._observation(), {"is_success": self.is_success(), "task": self.task}

    def step(self, action):
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        self._last, _, _, _, _ = self.sim.step(action)
        self.steps += 1
        success = self.is_success()
        truncated = self.steps >= self._max_episode_steps
        return self._observation(), float(success), success, truncated, {"is_success": success, "task": self.task}

    def render(self) -> np.ndarray:
        return self._render(["front"])["front"]

    def close(self):
        for renderer in self._renderers.values():
            renderer.close()
        for sim in self._sims.values():
            sim.close()

    # --- what the policy and the expert see ----------------------------------------------------

    def is_success(self) -> bool:
        return bool(self.sim._is_success(self._last["achieved_goal"], self.sim.goal))

    def _observation(self) -> dict:
        obs = self._last["observation"]
        if self.sim.has_object:  # drop object entries: the policy has to find the block in the images
            proprio = np.concatenate([obs[0:3], obs[9:11], obs[20:25]])
        else:
            proprio = obs
        if self.privileged:
            block = obs[3:6] if self.sim.has_object else np.zeros(3)
            proprio = np.concatenate([proprio, block, self.sim.goal])
        return {"pixels": self._render(CAMERAS), "agent_pos": proprio.astype(np.float64)}

    def _render(self, cameras) -> dict[str, np.ndarray]:
        self.sim._render_callback()  # moves the target marker to the goal (one mj_forward for all views)
        renderer = self._renderers[self.current]
        views = {}
        for camera in cameras:
            renderer.update_scene(self.sim.data, camera=free_camera(self.camera_poses[camera]))
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
            views[camera] = renderer.render().copy()
            if self.perturbation:
                views[camera] = self.perturbation.corrupt(views[camera], camera, self.steps)
        return views

    def privileged_state(self) -> dict:
        """Ground truth the scripted experts use (never given to the policy)."""
        obs = self._last["observation"]
        state = {"grip": obs[0:3].copy(), "goal": self.sim.goal.copy(), "task": self.current}
        if self.sim.has_object:
            state |= {"object": obs[3:6].copy(), "fingers": obs[9:11].copy()}
        return state
