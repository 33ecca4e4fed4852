"""`jepawam-demos`: roll out scripted experts and write a LeRobotDataset v3 to disk.

    jepawam-demos --env.task=reach,push,pick_place --num_episodes=1200,100,100 --repo_id=local/fetch --root=DIR
    jepawam-demos --env.type=jepawam_metaworld --env.task=mt10 --num_episodes=50 --root=DIR

`--env.type` chooses the tasks and their experts:
- `jepawam_fetch` (the default): the embedded Fetch tasks (sim/fetch_env.py) and their scripted experts. The
  demonstrations are DART-style: the env executes the expert action plus Gaussian noise (`--dart_noise`, 0.3),
  while the clean expert action is recorded, so the data covers the states a slightly wrong policy will visit.
- `metaworld` (LeRobot's env at LeRobot's 480-px render) or `jepawam_metaworld` (the same env at a CPU's render,
  sim/metaworld.py): each task's MetaWorld expert through LeRobot's env, in the schema of LeRobot's hub dataset
  `lerobot/metaworld_mt50` (sim/metaworld_demos.py). `--env.task` takes MetaWorld v3 names and the groups easy,
  medium, hard, very_hard (LeRobot's) and mt10.

Only successful rollouts are kept; the experts' success per task is printed. meta/stats.json holds the quantiles of
all frames for state and action (`dataset_statistics`), not LeRobot's per-episode averages.

`--num_episodes` is one count of rollouts for every task or one per task. Training samples frames, not episodes,
and a Fetch reach takes about 3 steps where a push or a pick-and-place takes about 20: counts per task set each
task's share.
"""

import shutil
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import numpy as np
from lerobot.envs.configs import EnvConfig
from lerobot.envs.configs import MetaworldEnv as MetaworldEnvConfig
from tqdm import tqdm

from lerobot_policy_jepawam.cli.common import fail, parse, switch
from lerobot_policy_jepawam.data.statistics import write_statistics
from lerobot_policy_jepawam.sim.config import JepaWamFetchEnvConfig, split_tasks
from lerobot_policy_jepawam.sim.tasks import CAMERA_NAMES, TASK_NAMES, state_dim

Rollouts = Callable[[str, list[int]], Iterator[tuple[list[dict], bool]]]  # (task, seeds) -> (frames, success)


def dataset_features(image_size: int, video: bool, privileged_state: bool = False) -> dict:
    image = {"dtype": "video" if video else "image", "shape": (image_size, image_size, 3),
             "names": ["height", "width", "channels"]}
    return {
        **{f"observation.images.{cam}": dict(image) for cam in CAMERA_NAMES},
        "observation.state": {"dtype": "float32", "shape": (state_dim(privileged_state),), "names": None},
        "action": {"dtype": "float32", "shape": (4,), "names": ["dx", "dy", "dz", "gripper"]},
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
                noisy = np.clip(action + rng.normal(0.0, dart_noise, 4), -1.0, 1.0)
                obs, _, success, truncated, _ = env.step(noisy)
                if success or truncated:
                    break
            yield frames, success
    finally:
        env.close()


def record(episodes: dict[str, int], repo_id: str, root: Path, image_size: int = 128,
           episode_length: int = 50, dart_noise: float = 0.3, video: bool = True, seed: int = 0,
           overwrite: bool = False, privileged_state: bool = False) -> dict[str, float]:
    """The Fetch tasks' demonstrations -> {task: share of rollouts kept}."""
    rollouts = partial(fetch_rollouts, image_size=image_size, episode_length=episode_length, dart_noise=dart_noise,
                       privileged_state=privileged_state, rng=np.random.default_rng(seed))
    return write_demos(episodes, rollouts, repo_id, root, 25, dataset_features(image_size, video, privileged_state),
                       video, seed, overwrite)


def record_metaworld(env_cfg: MetaworldEnvConfig, episodes: dict[str, int], repo_id: str, root: Path,
                     dart_noise: float = 0.0, video: bool = False, seed: int = 0,
                     overwrite: bool = False) -> dict[str, float]:
    """MetaWorld's experts through LeRobot's env as `env_cfg` builds it -> {task: share of rollouts kept}."""
    from lerobot_policy_jepawam.sim import metaworld_demos

    rollouts = partial(metaworld_demos.rollouts, env_cfg, dart_noise=dart_noise, rng=np.random.default_rng(seed))
    return write_demos(episodes, rollouts, repo_id, root, env_cfg.fps, metaworld_demos.hub_features(env_cfg, video),
                       video, seed, overwrite)


@dataclass
class DemosConfig:
    """Scripted experts' successful rollouts as a LeRobotDataset: `--env.type=jepawam_fetch` (default), `metaworld`
    or `jepawam_metaworld`, with `--env.task` and `--num_episodes` per task."""

    root: Path  # where the dataset is written
    env: EnvConfig = field(default_factory=JepaWamFetchEnvConfig)
    num_episodes: str = "100"  # rollouts per task: one count, or one per task in `--env.task`'s order
    repo_id: str | None = None  # default local/<env.type>
    # Std of the noise added to the executed action (DART); default 0.3 on the Fetch tasks, 0 on MetaWorld,
    # whose hub dataset holds the experts' own actions.
    dart_noise: float | None = None
    # Frames as videos or as PNG images; default videos on the Fetch tasks, images on MetaWorld (as the hub stores).
    video: bool | None = None
    seed: int = 0
    overwrite: bool = switch()  # replace an existing --root

    def __post_init__(self):
        self.episodes = episodes_per_task(self.tasks, self.num_episodes)

    @property
    def on_metaworld(self) -> bool:
        return isinstance(self.env, MetaworldEnvConfig)

    @property
    def tasks(self) -> list[str]:
        if self.on_metaworld:
            from lerobot_policy_jepawam.sim.metaworld import metaworld_tasks

            return metaworld_tasks(self.env.task)
        if not isinstance(self.env, JepaWamFetchEnvConfig):
            raise ValueError(f"`--env.type={self.env.type}` has no scripted experts here: choose jepawam_fetch, "
                             "metaworld or jepawam_metaworld")
        tasks = split_tasks(self.env.task)
        unknown = sorted(set(tasks) - set(TASK_NAMES))
        if unknown:
            raise ValueError(f"unknown `env.task` {unknown}: choose a comma list of {TASK_NAMES}")
        return tasks


def demos(cfg: DemosConfig) -> dict[str, float]:
    repo_id = cfg.repo_id or f"local/{cfg.env.type}"
    dart_noise = (0.0 if cfg.on_metaworld else 0.3) if cfg.dart_noise is None else cfg.dart_noise
    video = (not cfg.on_metaworld) if cfg.video is None else cfg.video
    if cfg.on_metaworld:
        rates = record_metaworld(cfg.env, cfg.episodes, repo_id, cfg.root, dart_noise, video, cfg.seed, cfg.overwrite)
    else:
        rates = record(cfg.episodes, repo_id, cfg.root, cfg.env.image_size, cfg.env.episode_length, dart_noise,
                       video, cfg.seed, cfg.overwrite, cfg.env.privileged_state)
    noise = f" with DART noise {dart_noise}" if dart_noise else ""
    for task, rate in rates.items():
        print(f"expert success{noise}: {task} {rate:.0%} ({round(rate * cfg.episodes[task])}/{cfg.episodes[task]} "
              "episodes kept)")
    print(f"dataset written to {cfg.root}")
    return rates


def cli_args(args: list[str]) -> list[str]:
    """The command line as draccus reads it: `--no-video`, the spelling from before the flags were LeRobot's, is
    `--video=false`, and without `--env.type` the env is the Fetch tasks, as it was then."""
    args = ["--video=false" if arg == "--no-video" else arg for arg in args]
    return args if any(arg.startswith("--env.type") for arg in args) else ["--env.type=jepawam_fetch", *args]


def main(argv: list[str] | None = None) -> None:
    cfg = parse(DemosConfig, cli_args(sys.argv[1:] if argv is None else argv))
    try:
        demos(cfg)
    except FileExistsError as err:
        fail(str(err))
