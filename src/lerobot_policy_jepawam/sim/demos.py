"""Scripted experts' rollouts recorded as a LeRobotDataset v3, the successful ones only: the Fetch tasks' experts
(`record`) with DART-style noise on the executed action, and MetaWorld's through LeRobot's env (`record_metaworld`,
sim/metaworld_demos.py). `jepawam-demos` (cli/demos.py) and the quickstart record through these.
"""

import shutil
from collections.abc import Callable, Iterator
from functools import partial
from pathlib import Path

import numpy as np
from lerobot.envs.configs import MetaworldEnv as MetaworldEnvConfig
from tqdm import tqdm

from lerobot_policy_jepawam.data.statistics import write_statistics
from lerobot_policy_jepawam.sim.tasks import ACTION_DIM, ACTION_NAMES, CAMERA_NAMES, EPISODE_LENGTH, FPS, state_dim

Rollouts = Callable[[str, list[int]], Iterator[tuple[list[dict], bool]]]  # (task, seeds) -> (frames, success)


def dataset_features(image_size: int, video: bool, privileged_state: bool = False) -> dict:
    image = {"dtype": "video" if video else "image", "shape": (image_size, image_size, 3),
             "names": ["height", "width", "channels"]}
    return {
        **{f"observation.images.{cam}": dict(image) for cam in CAMERA_NAMES},
        "observation.state": {"dtype": "float32", "shape": (state_dim(privileged_state),), "names": None},
        "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": list(ACTION_NAMES)},
    }


def episodes_per_task(tasks: list[str], num_episodes: str) -> dict[str, int]:
    """`num_episodes` "100" (every task) or "1200,100,100" (one per task, in order) -> {task: rollouts}."""
    counts = [c.strip() for c in str(num_episodes).split(",")]
    if len(counts) == 1:
        counts *= len(tasks)
    if len(counts) != len(tasks) or not all(c.isdigit() and int(c) > 0 for c in counts):
        raise ValueError(f"`num_episodes` {num_episodes!r} must be one positive count, or one per task of "
                         f"{tasks} (e.g. {','.join(['100'] * len(tasks))})")
    return dict(zip(tasks, map(int, counts), strict=True))


def video_backend() -> str:
    """The decoder LeRobot would fall back to, chosen without its noise: torchcodec needs FFmpeg's shared
    libraries, and where they are absent LeRobot logs each failed load (one traceback per FFmpeg version) in every
    process that builds a dataset before it settles on pyav."""
    try:
        import torchcodec.decoders  # noqa: F401
    except (ImportError, OSError, RuntimeError):
        return "pyav"
    return "torchcodec"


def write_demos(episodes: dict[str, int], rollouts: Rollouts, repo_id: str, root: Path, fps: int, features: dict,
                video: bool, seed: int, overwrite: bool) -> dict[str, float]:
    """Keep the successful rollouts of each task's episodes as a LeRobotDataset -> {task: share kept}."""
    import datasets
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if root.exists():
        if not overwrite:
            raise FileExistsError(f"{root} exists; pass --overwrite to replace it or choose another --root")
        shutil.rmtree(root)
    dataset = LeRobotDataset.create(repo_id, fps=fps, features=features, root=root, use_videos=video,
                                    video_backend=video_backend())
    datasets.disable_progress_bars()  # one "Map" bar per saved episode, inside the per-task bar
    rates = {}
    for task, num_episodes in episodes.items():
        seeds = [seed * 100_003 + episode for episode in range(num_episodes)]
        kept = 0
        bar = tqdm(rollouts(task, seeds), total=num_episodes, desc=f"demos {task}", unit="ep")
        for episode, (frames, success) in enumerate(bar, 1):
            if success:
                for frame in frames:
                    dataset.add_frame(frame)
                dataset.save_episode()
                kept += 1
            bar.set_postfix(success=f"{kept / episode:.0%}")
        rates[task] = kept / num_episodes
    dataset.finalize()
    write_statistics(root, dataset.meta.features)
    return rates


def fetch_rollouts(task: str, seeds: list[int], image_size: int, episode_length: int, dart_noise: float,
                   privileged_state: bool, rng: np.random.Generator) -> Iterator[tuple[list[dict], bool]]:
    from lerobot_policy_jepawam.sim.fetch_env import FetchLanguageEnv
    from lerobot_policy_jepawam.sim.tasks import expert_action

    env = FetchLanguageEnv(task, image_size=image_size, episode_length=episode_length,
                           privileged_state=privileged_state)
    try:
        for seed in seeds:
            obs, _ = env.reset(seed=seed)
            frames, success = [], False
            for _ in range(episode_length):
                action = expert_action(env.privileged_state())
                frames.append({
                    **{f"observation.images.{cam}": obs["pixels"][cam] for cam in CAMERA_NAMES},
                    "observation.state": obs["agent_pos"].astype(np.float32),
                    "action": action,
                    "task": env.task_description,
                })
                noisy = np.clip(action + rng.normal(0.0, dart_noise, ACTION_DIM), -1.0, 1.0)
                obs, _, success, truncated, _ = env.step(noisy)
                if success or truncated:
                    break
            yield frames, success
    finally:
        env.close()


def record(episodes: dict[str, int], repo_id: str, root: Path, image_size: int = 128,
           episode_length: int = EPISODE_LENGTH, dart_noise: float = 0.3, video: bool = True, seed: int = 0,
           overwrite: bool = False, privileged_state: bool = False) -> dict[str, float]:
    """The Fetch tasks' demonstrations -> {task: share of rollouts kept}."""
    rollouts = partial(fetch_rollouts, image_size=image_size, episode_length=episode_length, dart_noise=dart_noise,
                       privileged_state=privileged_state, rng=np.random.default_rng(seed))
    return write_demos(episodes, rollouts, repo_id, root, FPS, dataset_features(image_size, video, privileged_state),
                       video, seed, overwrite)


def record_metaworld(env_cfg: MetaworldEnvConfig, episodes: dict[str, int], repo_id: str, root: Path,
                     dart_noise: float = 0.0, video: bool = False, seed: int = 0,
                     overwrite: bool = False) -> dict[str, float]:
    """MetaWorld's experts through LeRobot's env as `env_cfg` builds it -> {task: share of rollouts kept}."""
    from lerobot_policy_jepawam.sim import metaworld_demos

    rollouts = partial(metaworld_demos.rollouts, env_cfg, dart_noise=dart_noise, rng=np.random.default_rng(seed))
    return write_demos(episodes, rollouts, repo_id, root, env_cfg.fps, metaworld_demos.hub_features(env_cfg, video),
                       video, seed, overwrite)
