"""`jepawam-robustness`: the paper's LIBERO-Plus robustness table, on the embedded Fetch tasks.

    jepawam-robustness --policy.path=CHECKPOINT --env.task=reach,push --eval.n_episodes=50 --output_dir=DIR

Loads the policy once, then runs LeRobot's own evaluation loop (`lerobot_eval.eval_policy_all`) in-distribution
and for every (dimension, level) of `--dimensions` x `--levels` (sim/perturbations.py). Every cell starts at the
same seed, so episode k meets the same goal and block in every cell and only the perturbation differs. It writes

- `robustness.json`: every cell's per-episode successes, success rate and wall time;
- `robustness.md`: the table laid out as the paper's (Cam. Rob. Lang. Lit. Back. Noi. Lay. Avg., where Avg. is
  the mean of the seven perturbed columns, as there), one row per task and level, plus an ID column;
- `robustness.png`: success per dimension and level as bars; `perturbations.png`: a frame of every perturbation
  at every level next to the unperturbed one; `videos/<cell>/`: `--videos_per_cell` rollouts per task and cell.

Other flags are lerobot-eval's (`--eval.batch_size`, `--policy.device`, `--seed`, `--env.image_size`, ...).
"""

import json
import statistics
import sys
import textwrap
import time
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from lerobot.configs.eval import EvalPipelineConfig

from lerobot_policy_jepawam.cli.common import fail, parse, saved_figure
from lerobot_policy_jepawam.sim.config import JepaWamFetchEnvConfig, split_tasks
from lerobot_policy_jepawam.sim.tasks import PERTURBATION_LEVELS, PERTURBATIONS

COLUMNS = dict(zip(PERTURBATIONS, ("Cam.", "Rob.", "Lang.", "Lit.", "Back.", "Noi.", "Lay."), strict=True))
IN_DISTRIBUTION = "none"


@dataclass
class RobustnessConfig(EvalPipelineConfig):
    """lerobot-eval's flags, run once in-distribution and once per perturbation (dimension, level) of the Fetch
    env, all from `--seed`."""

    env: JepaWamFetchEnvConfig = field(default_factory=JepaWamFetchEnvConfig)  # the perturbations live there
    dimensions: str = ",".join(PERTURBATIONS)  # a comma list of PERTURBATIONS
    levels: str = ",".join(map(str, PERTURBATION_LEVELS))  # a comma list of severities
    videos_per_cell: int = 1  # rollouts rendered per task and cell (0: none)

    def __post_init__(self):
        super().__post_init__()
        if self.env.perturbation is not None:
            raise ValueError("`--env.perturbation` is set by the sweep for each cell; choose them with --dimensions")
        unknown = sorted(set(self.dimension_list) - set(PERTURBATIONS))
        if unknown or not self.dimension_list:
            raise ValueError(f"`--dimensions` {self.dimensions!r}: choose a comma list from {PERTURBATIONS}")
        if not self.level_list or not set(self.level_list) <= set(PERTURBATION_LEVELS):
            raise ValueError(f"`--levels` {self.levels!r}: choose a comma list from {PERTURBATION_LEVELS}")
        if self.policy is None:
            raise ValueError("pass `--policy.path=CHECKPOINT` (a local pretrained_model directory or a hub id)")

    @property
    def dimension_list(self) -> list[str]:
        return split_tasks(self.dimensions)

    @property
    def level_list(self) -> list[int]:
        return [int(x) if x.isdigit() else -1 for x in split_tasks(self.levels)]

    @property
    def cells(self) -> list[tuple[str, int]]:
        return [(IN_DISTRIBUTION, 0)] + [(d, lvl) for d in self.dimension_list for lvl in self.level_list]


def sweep(cfg: RobustnessConfig) -> list[dict]:
    """One LeRobot evaluation per cell with one loaded policy; a result per (cell, task)."""
    import torch
    from lerobot.envs.factory import make_env, make_env_pre_post_processors
    from lerobot.policies.factory import make_policy, make_pre_post_processors
    from lerobot.scripts.lerobot_eval import eval_policy_all
    from lerobot.utils.random_utils import set_seed
    from tqdm import tqdm

    set_seed(cfg.seed)
    policy = make_policy(cfg=cfg.policy, env_cfg=cfg.env, rename_map=cfg.rename_map)
    policy.eval()
    preprocessor, postprocessor = make_pre_post_processors(
        policy_cfg=cfg.policy, pretrained_path=cfg.policy.pretrained_path,
        preprocessor_overrides={"device_processor": {"device": str(policy.config.device)},
                                "rename_observations_processor": {"rename_map": cfg.rename_map}})
    env_preprocessor, env_postprocessor = make_env_pre_post_processors(env_cfg=cfg.env, policy_cfg=cfg.policy)
    device_type = torch.device(policy.config.device).type
    results = []
    bar = tqdm(cfg.cells, desc="robustness", unit="cell")
    for dimension, level in bar:
        name = cell_name(dimension, level)
        bar.set_postfix_str(name)
        env_cfg = replace(cfg.env, perturbation=None if level == 0 else dimension, perturbation_level=level or 1)
        start = time.perf_counter()
        envs = make_env(env_cfg, n_envs=cfg.eval.batch_size, use_async_envs=cfg.eval.use_async_envs)
        with torch.no_grad(), torch.autocast(device_type) if cfg.policy.use_amp else nullcontext():
            info = eval_policy_all(  # closes the envs
                envs, policy, env_preprocessor, env_postprocessor, preprocessor, postprocessor, cfg.eval.n_episodes,
                max_episodes_rendered=cfg.videos_per_cell, videos_dir=Path(cfg.output_dir) / "videos" / name,
                start_seed=cfg.seed)
        seconds = time.perf_counter() - start
        cell = []
        for task in info["per_task"]:
            successes = [bool(s) for s in task["metrics"]["successes"]]
            cell.append({"dimension": dimension, "level": level, "task": task["task_group"],
                         "pc_success": 100.0 * float(np.mean(successes)), "n_episodes": len(successes),
                         "successes": successes, "cell_s": seconds,
                         "video_paths": [str(p) for p in task["metrics"].get("video_paths", [])]})
        results += cell
        bar.set_postfix_str(f"{name}: {statistics.mean(r['pc_success'] for r in cell):.0f}%")
    return results


def cell_name(dimension: str, level: int) -> str:
    return "in_distribution" if level == 0 else f"{dimension}_{level}"


# --- reports ------------------------------------------------------------------------------------------


def _rate(results: list[dict], **match) -> float | None:
    """Success rate (%) over every episode of the matching results, None where nothing matches."""
    hits = [s for r in results if all(r[k] == v for k, v in match.items()) for s in r["successes"]]
    return 100.0 * float(np.mean(hits)) if hits else None


def table_rows(results: list[dict], tasks: list[str], levels: list[int]) -> list[dict]:
    """Rows of the paper's table: per task and level, then over levels, then (with several tasks) over tasks."""
    rows = []
    task_groups = [[t] for t in tasks] + ([tasks] if len(tasks) > 1 else [])
    for group in task_groups:
        for level in [*levels, None] if len(levels) > 1 else levels:
            pick = [r for r in results if r["task"] in group and (level is None or r["level"] in (0, level))]
            row = {"task": group[0] if len(group) == 1 else "all tasks",
                   "level": "all" if level is None else str(level), "ID": _rate(pick, level=0)}
            row |= {dim: _rate(pick, dimension=dim) for dim in PERTURBATIONS}
            perturbed = [row[dim] for dim in PERTURBATIONS if row[dim] is not None]
            rows.append(row | {"Avg.": statistics.mean(perturbed) if perturbed else None})
    return rows


def markdown(rows: list[dict], n_episodes: int, seed: int) -> str:
    def fmt(value):
        return "–" if value is None else f"{value:.1f}"

    head = ["Task", "Level", "ID", *COLUMNS.values(), "Avg."]
    lines = [f"Success rate (%), {n_episodes} episodes per task and cell from seed {seed}; Avg. is the mean of the "
             "perturbed columns.", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in rows:
        cells = [row["task"], row["level"], fmt(row["ID"]), *(fmt(row[d]) for d in PERTURBATIONS), fmt(row["Avg."])]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def bar_chart(results: list[dict], tasks: list[str], levels: list[int], path: Path) -> None:
    from matplotlib import colormaps

    width = 0.8 / len(levels)
    figure = saved_figure(path, ncols=len(tasks), figsize=(6.5 * len(tasks), 3.4), squeeze=False, sharey=True)
    with figure as (_, axes):
        for ax, task in zip(axes[0], tasks, strict=True):
            bars = ax.bar(0, _rate(results, task=task, level=0), 0.6, color="0.35", label="in-distribution")
            ax.bar_label(bars, fmt="%.0f", fontsize=6)
            for i, level in enumerate(levels):
                rates = {x: _rate(results, task=task, dimension=d, level=level) for x, d in enumerate(PERTURBATIONS, 1)}
                rates = {x - 0.4 + width * (i + 0.5): r for x, r in rates.items() if r is not None}  # swept dimensions
                bars = ax.bar(list(rates), list(rates.values()), width, label=f"level {level}",
                              color=colormaps["viridis"](0.2 + 0.6 * i / max(1, len(levels) - 1)))
                ax.bar_label(bars, fmt="%.0f", fontsize=6)
            ax.set_xticks(range(len(PERTURBATIONS) + 1), ["ID", *COLUMNS.values()])
            ax.set_ylim(0, 108)
            ax.set_title(f"{task} (episodes per bar: {results[0]['n_episodes']})")
            ax.grid(axis="y", alpha=0.3)
        axes[0][0].set_ylabel("success (%)")
        axes[0][-1].legend(fontsize=7, loc="upper right")


def frame_grid(env_cfg: JepaWamFetchEnvConfig, task: str, dimensions: list[str], levels: list[int], seed: int,
               path: Path) -> None:
    """The front view after reset(seed) of every (dimension, level), the unperturbed frame in the first column."""
    from lerobot_policy_jepawam.sim.fetch_env import FetchLanguageEnv

    def first_frame(dimension, level):
        env = FetchLanguageEnv(task, image_size=env_cfg.image_size, perturbation=dimension, perturbation_level=level)
        obs, info = env.reset(seed=seed)
        env.close()
        return obs["pixels"]["front"], info["task"]

    reference, instruction = first_frame(None, 1)
    with saved_figure(path, dpi=110, nrows=len(dimensions), ncols=len(levels) + 1, squeeze=False,
                      figsize=(2.1 * (len(levels) + 1), 2.3 * len(dimensions))) as (fig, axes):
        for row, dimension in zip(axes, dimensions, strict=True):
            cells = [(reference, instruction, "in-distribution")]
            cells += [(*first_frame(dimension, level), f"{dimension} {level}") for level in levels]
            for ax, (image, text, title) in zip(row, cells, strict=True):
                ax.imshow(image)
                ax.set_xticks([]), ax.set_yticks([])
                caption = title + ("\n" + textwrap.fill(f'"{text}"', 30) if dimension == "language" else "")
                ax.set_title(caption, fontsize=6.5)
        fig.suptitle(f"{task}, seed {seed}", fontsize=9)


def write_reports(cfg: RobustnessConfig, results: list[dict]) -> dict:
    out = Path(cfg.output_dir)
    tasks = list(dict.fromkeys(r["task"] for r in results))
    rows = table_rows(results, tasks, cfg.level_list)
    table = markdown(rows, cfg.eval.n_episodes, cfg.seed)
    cell_s = [r["cell_s"] for r in {(r["dimension"], r["level"]): r for r in results}.values()]
    summary = {
        "policy": str(cfg.policy.pretrained_path), "seed": cfg.seed, "n_episodes": cfg.eval.n_episodes,
        "env": {k: v for k, v in asdict(cfg.env).items() if k not in ("features", "features_map")},
        "seconds_per_cell": {"median": statistics.median(cell_s), "min": min(cell_s), "max": max(cell_s)},
        "table": rows, "cells": results,
    }
    (out / "robustness.json").write_text(json.dumps(summary, indent=2) + "\n")
    (out / "robustness.md").write_text(table)
    bar_chart(results, tasks, cfg.level_list, out / "robustness.png")
    frame_grid(cfg.env, split_tasks(cfg.env.task)[0], cfg.dimension_list, cfg.level_list, cfg.seed,
               out / "perturbations.png")
    return summary


def robustness(cfg: RobustnessConfig) -> None:
    Path(cfg.output_dir).mkdir(parents=True, exist_ok=True)
    summary = write_reports(cfg, sweep(cfg))
    print((Path(cfg.output_dir) / "robustness.md").read_text())
    print(f"{len(cfg.cells)} cells, median {summary['seconds_per_cell']['median']:.1f} s per cell; robustness.json, "
          f"robustness.md, robustness.png and perturbations.png in {cfg.output_dir}")


def main() -> None:
    from lerobot.utils.utils import init_logging

    # The env is fixed, yet a lerobot-eval habit `--env.type=jepawam_fetch` should not fail the parse.
    args = sys.argv[1:]
    types = {arg.partition("=")[2] for arg in args if arg.startswith("--env.type=")}
    if types - {"jepawam_fetch"}:
        fail(f"the perturbations exist only on --env.type=jepawam_fetch, not {types}")
    cfg = parse(RobustnessConfig, [arg for arg in args if not arg.startswith("--env.type=")])
    init_logging()
    robustness(cfg)
