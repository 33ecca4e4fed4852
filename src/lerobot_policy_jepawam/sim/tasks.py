"""The Fetch language tasks (`TASKS`): each one's gymnasium-robotics scene, English instruction and scripted expert,
and what they all share: the control rate, the episode length, the two cameras, the action's and the state's layout and
LIBERO-Plus's perturbation dimensions.

The experts read the simulator's ground truth (`FetchLanguageEnv.privileged_state`) and are stateless, so they
recover from perturbed states, which is what DART-style noisy demonstrations need. The scenes are named, not
imported: sim/fetch_env.py loads them with the simulator.
"""

from collections.abc import Callable
from typing import NamedTuple

import numpy as np

STEP = 0.05  # Fetch moves the gripper by 5 cm per unit of action
FPS = 25  # gymnasium-robotics' Fetch steps 20 MuJoCo substeps of 2 ms per action
EPISODE_LENGTH = 50  # gymnasium-robotics' Fetch default (`max_episode_steps`)
ACTION_NAMES = ("dx", "dy", "dz", "gripper")  # gripper displacement in units of STEP, then open (1) / close (-1)
ACTION_DIM = len(ACTION_NAMES)
CAMERA_NAMES = ("front", "side")
STATE_DIM = 10  # gripper position (3), finger joints (2), gripper velocity (3), finger velocities (2)
PRIVILEGED_DIM = 6  # block position (3, zeros in reach) and target position (3): a diagnostic, off by default
# LIBERO-Plus's dimensions, in its table's column order; each has severity levels 1-3 on the Fetch tasks
# (sim/perturbations.py), 1-5 on MetaWorld (sim/metaworld_perturbations.py).
PERTURBATIONS = ("camera", "robot", "language", "light", "background", "noise", "layout")
PERTURBATION_LEVELS = (1, 2, 3)


def state_dim(privileged_state: bool = False) -> int:
    return STATE_DIM + PRIVILEGED_DIM * privileged_state


def check_perturbation(dimension: str | None, level: int, levels: tuple[int, ...] = PERTURBATION_LEVELS) -> None:
    """`levels`: the env's own severities (these Fetch tasks' by default)."""
    if dimension is not None and dimension not in PERTURBATIONS:
        raise ValueError(f"unknown `env.perturbation` {dimension!r}: choose from {PERTURBATIONS} (or leave it unset)")
    if level not in levels:
        raise ValueError(f"`env.perturbation_level` must be one of {levels}, got {level!r}")
    if dimension is None and level != 1:
        raise ValueError("`env.perturbation_level` needs `env.perturbation` (e.g. --env.perturbation=light)")


def band(rng: np.random.Generator, bounds, level: int, signed: bool = True) -> float:
    """A draw from level `level`'s band of `bounds` (the upper edge of each level's band; level 1 starts at half the
    first), with a random sign when `signed`: both envs' perturbations grade their parameters this way."""
    low = bounds[level - 2] if level > 1 else bounds[0] / 2
    value = rng.uniform(low, bounds[level - 1])
    return value * rng.choice((-1.0, 1.0)) if signed else value


def _toward(target: np.ndarray, grip: np.ndarray, gain: float = 1.0) -> np.ndarray:
    return np.clip(gain * (target - grip) / STEP, -1.0, 1.0)


def reach(s: dict) -> np.ndarray:
    return np.append(_toward(s["goal"], s["grip"], 1.5), 0.0)


def pick_place(s: dict) -> np.ndarray:
    grip, obj, goal = s["grip"], s["object"], s["goal"]
    xy_gap = np.linalg.norm(obj[:2] - grip[:2])
    held = xy_gap < 0.02 and abs(obj[2] - grip[2]) < 0.02 and s["fingers"].sum() < 0.05
    if held:
        return np.append(_toward(goal, grip, 1.5), -1.0)
    if xy_gap > 0.015:  # hover above the block, fingers open, before going down
        target = obj + np.array([0.0, 0.0, 0.06])
        if grip[2] < obj[2] + 0.03:  # too low: rise first so the fingers clear the block
            target = np.array([grip[0], grip[1], obj[2] + 0.06])
        return np.append(_toward(target, grip, 1.5), 1.0)
    if grip[2] - obj[2] > 0.01:
        return np.append(_toward(obj, grip, 1.5), 1.0)
    return np.array([0.0, 0.0, 0.0, -1.0])


def push(s: dict) -> np.ndarray:
    grip, obj, goal = s["grip"], s["object"], s["goal"]
    to_goal = goal[:2] - obj[:2]
    direction = to_goal / max(np.linalg.norm(to_goal), 1e-6)
    rel = grip[:2] - obj[:2]
    along = rel @ direction
    lateral = np.linalg.norm(rel - along * direction)
    behind = obj[:2] - 0.055 * direction
    if along > -0.035 or lateral > 0.02:  # not yet behind the block: go around it from above
        if np.linalg.norm(grip[:2] - behind) > 0.012:
            height = obj[2] + 0.06 if np.linalg.norm(rel) < 0.08 or grip[2] > obj[2] + 0.02 else grip[2]
            if grip[2] < obj[2] + 0.04 and np.linalg.norm(rel) < 0.08:
                return np.array([0.0, 0.0, 1.0, 0.0])
            return np.append(_toward(np.append(behind, height), grip, 1.5), 0.0)
        return np.append(_toward(np.append(behind, obj[2]), grip, 1.5), 0.0)
    if grip[2] > obj[2] + 0.01:
        return np.append(_toward(np.append(behind, obj[2]), grip, 1.5), 0.0)
    # Behind and low: push along the goal direction, steering out lateral drift.
    target = goal[:2] - 0.03 * direction + (obj[:2] - (grip[:2] - along * direction)) * 0.5
    move = _toward(np.append(target, obj[2]), grip, 1.0)
    return np.append(move, 0.0)


class FetchTask(NamedTuple):
    scene: str  # `<module>.<class>` in gymnasium_robotics.envs.fetch
    instruction: str
    expert: Callable[[dict], np.ndarray]


TASKS = {
    "reach": FetchTask("reach.MujocoFetchReachEnv", "reach the red target with the gripper", reach),
    "push": FetchTask("push.MujocoFetchPushEnv", "push the black block to the red target", push),
    "pick_place": FetchTask("pick_and_place.MujocoFetchPickAndPlaceEnv",
                            "pick up the black block and place it at the red target", pick_place),
}
TASK_NAMES = tuple(TASKS)


def expert_action(state: dict) -> np.ndarray:
    return TASKS[state["task"]].expert(state).astype(np.float32)
