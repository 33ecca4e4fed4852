"""`jepawam-robustness`: the paper's LIBERO-Plus robustness table, on the Fetch tasks or on MetaWorld.

    jepawam-robustness --policy.path=CHECKPOINT --env.task=reach,push --eval.n_episodes=50 --output_dir=DIR
    jepawam-robustness --env.type=jepawam_metaworld --env.task=door-open-v3,drawer-close-v3 \
        --policy.path=CHECKPOINT --eval.n_episodes=20 --output_dir=DIR [--dimensions=camera,light] [--levels=1,5]

Any LeRobot policy checkpoint (jepa_wam, act, diffusion, ...). It loads the policy once, then runs LeRobot's own
evaluation loop (`lerobot_eval.eval_policy_all`) on every cell: a (task, dimension, level) of `--env.task` x
`--dimensions` x `--levels`, plus each task's in-distribution cell (dimension "none", level 0). Levels are the env's
own (`--env.type=jepawam_fetch`, the default: 1-3, sim/perturbations.py; `jepawam_metaworld`: 1-5,
sim/metaworld_perturbations.py); `--levels` defaults to all of them. Every cell starts at the same seed, so episode k
meets the same scene in every cell, and each cell seeds torch's generator from it afresh, so only the perturbation
differs: the comparison is paired, and a cell records the same episodes in any shard or resume.

Each cell's result is its own record, written as the cell finishes: `DIR/cells/<task>/<cell>.json` (`<cell>`:
`in_distribution` or `<dimension>_<level>`) with its per-episode successes, rate, seconds, seed, episodes, policy and
env settings. A rerun skips the cells recorded (resume); records of another policy, seed, `--eval.n_episodes` or env
settings in the same DIR are refused. `--shard=K/N` (1-based: 1/N ... N/N) runs only cells K, K+N, K+2N, ... of the
ordered cell list (task by task, in-distribution first, then dimension by dimension and level by level), so a SLURM
array or a Ray job spreads the sweep; `--merge=true` then writes the reports from every record in DIR and needs no
policy. An unsharded run writes them at its end (cli/robustness_reports.py):

- `robustness.md`: the table laid out as the paper's (ID, Cam. Rob. Lang. Lit. Back. Noi. Lay., Avg., the mean of
  the perturbed columns, as there), per task and level and over tasks, each cell with its Wilson 95 % interval; and
  per dimension and level, pooled over tasks, the episodes solved only unperturbed / only perturbed and the exact
  McNemar p;
- `robustness.json`: all of it and every record; `robustness.png`: success per dimension and level as bars with
  their intervals; `perturbations.png`: the first frame of every perturbation at every level next to the
  unperturbed one; `videos/<cell>/`: `--videos_per_cell` rollouts per task and cell.

Other flags are lerobot-eval's (`--eval.batch_size`, `--policy.device`, `--seed`, `--env.image_size`, ...).
"""

import json
import re
import sys
import time
from contextlib import nullcontext
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import SimpleNamespace
from typing import NamedTuple

import numpy as np
from lerobot.configs.eval import EvalPipelineConfig
from lerobot.envs.configs import EnvConfig

from lerobot_policy_jepawam.cli.common import parse
from lerobot_policy_jepawam.cli.robustness_reports import (
    IN_DISTRIBUTION,
    check_records,
    env_settings,
    identity,
    read_records,
    write_reports,
)
from lerobot_policy_jepawam.data.files import write_atomically
from lerobot_policy_jepawam.flags import switch
from lerobot_policy_jepawam.sim.config import JepaWamFetchEnvConfig, split_tasks
from lerobot_policy_jepawam.sim.metaworld import METAWORLD_LEVELS, JepaWamMetaworldEnvConfig, metaworld_tasks
from lerobot_policy_jepawam.sim.tasks import PERTURBATION_LEVELS, PERTURBATIONS

ENV_TYPES = {"jepawam_fetch": JepaWamFetchEnvConfig, "jepawam_metaworld": JepaWamMetaworldEnvConfig}
SHARD = re.compile(r"(\d+)/(\d+)")


def env_levels(env: EnvConfig) -> tuple[int, ...]:
    """The env's own perturbation severities."""
    return METAWORLD_LEVELS if isinstance(env, JepaWamMetaworldEnvConfig) else PERTURBATION_LEVELS


def env_tasks(env: EnvConfig) -> list[str]:
    """`--env.task` -> the tasks a cell is run on, one at a time (MetaWorld's groups such as `mt10` spelt out)."""
    return metaworld_tasks(env.task) if isinstance(env, JepaWamMetaworldEnvConfig) else split_tasks(env.task)


class Cell(NamedTuple):
    task: str
    dimension: str  # IN_DISTRIBUTION or one of PERTURBATIONS
    level: int  # 0 in distribution

    @property
    def name(self) -> str:
        return "in_distribution" if self.level == 0 else f"{self.dimension}_{self.level}"

    def record(self, out: Path) -> Path:
        return Path(out) / "cells" / self.task / f"{self.name}.json"


def cell_env(env: EnvConfig, cell: Cell) -> EnvConfig:
    """The env config of one cell: its task alone, perturbed as the cell is."""
    return replace(env, task=cell.task, perturbation=None if cell.level == 0 else cell.dimension,
                   perturbation_level=cell.level or 1)


@dataclass
class RobustnessConfig(EvalPipelineConfig):
    """lerobot-eval's flags, run on every (task, dimension, level) cell of the env and in distribution, all from
    `--seed`."""

    # --env.type: jepawam_fetch (the default) or jepawam_metaworld; the perturbations live there.
    env: EnvConfig = field(default_factory=JepaWamFetchEnvConfig)
    dimensions: str = ",".join(PERTURBATIONS)  # a comma list of PERTURBATIONS
    levels: str = ""  # a comma list of the env's severities (Fetch 1-3, MetaWorld 1-5); default: all of them
    videos_per_cell: int = 1  # rollouts rendered per task and cell (0: none)
    # K/N, 1-based (1/N ... N/N): run only cells K, K+N, K+2N, ... of the ordered cell list; then --merge=true.
    shard: str | None = None
    merge: bool = switch()  # only write the reports from every record under --output_dir (needs no policy)

    def __post_init__(self):
        super().__post_init__()
        if not isinstance(self.env, tuple(ENV_TYPES.values())):
            raise ValueError(f"--env.type={self.env.type}: the perturbations exist only on "
                             + " and ".join(f"--env.type={name}" for name in ENV_TYPES))
        if getattr(self.env, "perturbation", None) is not None:
            raise ValueError("`--env.perturbation` is set by the sweep for each cell; choose them with --dimensions")
        if self.merge:
            if self.shard is not None:
                raise ValueError("`--merge=true` reads the records of every shard: drop --shard")
            return
        unknown = sorted(set(self.dimension_list) - set(PERTURBATIONS))
        if unknown or not self.dimension_list:
            raise ValueError(f"`--dimensions` {self.dimensions!r}: choose a comma list from {PERTURBATIONS}")
        if not self.level_list or not set(self.level_list) <= set(env_levels(self.env)):
            raise ValueError(f"`--levels` {self.levels!r}: choose a comma list from {env_levels(self.env)} "
                             f"(--env.type={self.env.type}'s levels)")
        env_tasks(self.env)  # a bad --env.task fails here, before any cell runs
        self.shard_of  # validates --shard
        if self.seed is None:
            raise ValueError("`--seed`: every cell starts at the same seed, so that its episodes pair; give one")
        if self.policy is None:
            raise ValueError("pass `--policy.path=CHECKPOINT` (a local pretrained_model directory or a hub id), "
                             "or --merge=true to write the reports of the records already in --output_dir")

    @property
    def dimension_list(self) -> list[str]:
        return list(dict.fromkeys(split_tasks(self.dimensions)))

    @property
    def level_list(self) -> list[int]:
        given = split_tasks(self.levels)
        levels = [int(x) if x.isdigit() else -1 for x in given] if given else env_levels(self.env)
        return list(dict.fromkeys(levels))

    @property
    def shard_of(self) -> tuple[int, int]:
        """`--shard=K/N` -> (K, N), 1-based; (1, 1) unsharded."""
        found = SHARD.fullmatch((self.shard or "1/1").replace(" ", ""))
        if not found or not 1 <= int(found[1]) <= int(found[2]):
            raise ValueError(f"`--shard` {self.shard!r}: give K/N with 1 <= K <= N, 1-based (e.g. "
                             "--shard=$SLURM_ARRAY_TASK_ID/8 under sbatch --array=1-8)")
        return int(found[1]), int(found[2])

    @property
    def cells(self) -> list[Cell]:
        """Every cell of the sweep, in its fixed order: task by task, in distribution first."""
        swept = [(IN_DISTRIBUTION, 0)] + [(d, lvl) for d in self.dimension_list for lvl in self.level_list]
        return [Cell(task, d, lvl) for task in env_tasks(self.env) for d, lvl in swept]

    @property
    def shard_cells(self) -> list[Cell]:
        """The cells of `--shard=K/N`: every N-th from the K-th on."""
        k, n = self.shard_of
        return self.cells[k - 1::n]


def policy_id(cfg: RobustnessConfig) -> str:
    """The checkpoint the records name: a local directory's absolute path, else the hub id."""
    path = Path(str(cfg.policy.pretrained_path))
    return str(path.resolve()) if path.exists() else str(cfg.policy.pretrained_path)


def load_policy(cfg: RobustnessConfig) -> SimpleNamespace:
    """The policy and the four processors LeRobot's evaluation loop takes, loaded once for every cell."""
    from lerobot.envs.factory import make_env_pre_post_processors
    from lerobot.policies.factory import make_policy, make_pre_post_processors
    from lerobot.utils.random_utils import set_seed

    set_seed(cfg.seed)
    policy = make_policy(cfg=cfg.policy, env_cfg=cfg.env, rename_map=cfg.rename_map)
    policy.eval()
    preprocessor, postprocessor = make_pre_post_processors(
        policy_cfg=cfg.policy, pretrained_path=cfg.policy.pretrained_path,
        preprocessor_overrides={"device_processor": {"device": str(policy.config.device)},
                                "rename_observations_processor": {"rename_map": cfg.rename_map}})
    env_preprocessor, env_postprocessor = make_env_pre_post_processors(env_cfg=cfg.env, policy_cfg=cfg.policy)
    return SimpleNamespace(policy=policy, preprocessor=preprocessor, postprocessor=postprocessor,
                           env_preprocessor=env_preprocessor, env_postprocessor=env_postprocessor)


def evaluate_cell(cfg: RobustnessConfig, loaded: SimpleNamespace, cell: Cell) -> dict:
    """LeRobot's evaluation of one cell -> its successes, episode by episode, and its videos."""
    import torch
    from lerobot.envs.factory import make_env
    from lerobot.scripts.lerobot_eval import eval_policy_all
    from lerobot.utils.random_utils import set_seed

    envs = make_env(cell_env(cfg.env, cell), n_envs=cfg.eval.batch_size, use_async_envs=cfg.eval.use_async_envs)
    # A policy sampling from torch's global stream (LeRobot's diffusion; jepa_wam seeds each episode's noise itself)
    # draws the same noise in a cell whichever cells ran before it, so a shard, a resume and a whole sweep agree.
    set_seed(cfg.seed)
    device_type = torch.device(loaded.policy.config.device).type
    with torch.no_grad(), torch.autocast(device_type) if cfg.policy.use_amp else nullcontext():
        info = eval_policy_all(  # closes the envs
            envs, loaded.policy, loaded.env_preprocessor, loaded.env_postprocessor, loaded.preprocessor,
            loaded.postprocessor, cfg.eval.n_episodes, max_episodes_rendered=cfg.videos_per_cell,
            videos_dir=Path(cfg.output_dir) / "videos" / cell.name, start_seed=cfg.seed)
    [task] = info["per_task"]
    return {"successes": [bool(s) for s in task["metrics"]["successes"]],
            "video_paths": [str(p) for p in task["metrics"].get("video_paths", [])]}


def run_record(cfg: RobustnessConfig, cell: Cell | None = None) -> dict:
    """What every record of this run holds besides its result (`cell`: that cell's task and perturbation)."""
    env = cfg.env if cell is None else cell_env(cfg.env, cell)
    return {"policy": policy_id(cfg), "policy_type": cfg.policy.type, "seed": cfg.seed,
            "n_episodes": cfg.eval.n_episodes, "env": env_settings(env)}


def sweep(cfg: RobustnessConfig) -> tuple[int, int]:
    """Every cell of the shard not yet recorded, each recorded as it finishes -> (cells run, cells skipped)."""
    from tqdm import tqdm

    out = Path(cfg.output_dir)
    check_records(read_records(out), identity(run_record(cfg)), "this run")
    mine = cfg.shard_cells
    todo = [cell for cell in mine if not cell.record(out).is_file()]
    if not todo:
        return 0, len(mine)
    loaded = load_policy(cfg)
    bar = tqdm(todo, desc="robustness", unit="cell")
    for cell in bar:
        bar.set_postfix_str(f"{cell.task} {cell.name}")
        start = time.perf_counter()
        got = evaluate_cell(cfg, loaded, cell)
        if len(got["successes"]) != cfg.eval.n_episodes:
            raise RuntimeError(f"{cell}: {len(got['successes'])} episodes, not --eval.n_episodes")
        record = {"task": cell.task, "dimension": cell.dimension, "level": cell.level,
                  "pc_success": 100.0 * float(np.mean(got["successes"])), **got,
                  "seconds": round(time.perf_counter() - start, 2), **run_record(cfg, cell)}
        path = cell.record(out)
        path.parent.mkdir(parents=True, exist_ok=True)
        write_atomically(path, lambda tmp, record=record: tmp.write_text(json.dumps(record, indent=1) + "\n"))
        bar.set_postfix_str(f"{cell.task} {cell.name}: {record['pc_success']:.0f}%")
    return len(todo), len(mine) - len(todo)


def robustness(cfg: RobustnessConfig) -> dict | None:
    """The sweep (or `--merge`), then the reports where it was not one shard of several -> their summary."""
    out = Path(cfg.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    if not cfg.merge:
        ran, skipped = sweep(cfg)
        k, n = cfg.shard_of
        print(f"{'' if n == 1 else f'shard {k}/{n}: '}{ran} cells run, {skipped} already recorded in {out / 'cells'}")
        if n > 1:
            print(f"once every shard is done: jepawam-robustness --merge=true --output_dir={out}")
            return None
    summary = write_reports(out)
    print((out / "robustness.md").read_text())
    print(f"{len(summary['cells'])} cells, median {summary['seconds_per_cell']['median']:.1f} s per cell; "
          f"robustness.json, robustness.md, robustness.png and perturbations.png in {out}")
    return summary


def with_env_type(args: list[str]) -> list[str]:
    """The command line with `--env.type=jepawam_fetch` where it names none: draccus reads an `--env.<setting>` only
    with the env's type."""
    return args if any(arg.startswith("--env.type") for arg in args) else ["--env.type=jepawam_fetch", *args]


def main() -> None:
    from lerobot.utils.utils import init_logging

    cfg = parse(RobustnessConfig, with_env_type(sys.argv[1:]))
    init_logging()
    robustness(cfg)
