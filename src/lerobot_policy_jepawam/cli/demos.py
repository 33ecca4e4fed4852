"""`jepawam-demos`: roll out scripted experts and write a LeRobotDataset v3 to disk (sim/demos.py records them).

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

import sys
from dataclasses import dataclass, field
from pathlib import Path

from lerobot.envs.configs import EnvConfig
from lerobot.envs.configs import MetaworldEnv as MetaworldEnvConfig

from lerobot_policy_jepawam.cli.common import fail, parse
from lerobot_policy_jepawam.compat import flag_spellings
from lerobot_policy_jepawam.flags import switch
from lerobot_policy_jepawam.sim.config import JepaWamFetchEnvConfig, split_tasks
from lerobot_policy_jepawam.sim.demos import episodes_per_task, record, record_metaworld
from lerobot_policy_jepawam.sim.tasks import TASK_NAMES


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
    """The command line as draccus reads it: 0.1.0's spellings respelt, and `--env.type=jepawam_fetch` where none is
    given, since draccus decodes no `--env.*` flag without the env's type."""
    args = flag_spellings.respell(args)
    return args if any(arg.startswith("--env.type") for arg in args) else ["--env.type=jepawam_fetch", *args]


def main(argv: list[str] | None = None) -> None:
    cfg = parse(DemosConfig, cli_args(sys.argv[1:] if argv is None else argv))
    try:
        demos(cfg)
    except FileExistsError as err:
        fail(str(err))


if __name__ == "__main__":
    main()
