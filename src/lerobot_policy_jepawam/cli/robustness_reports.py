"""`jepawam-robustness`'s records and the reports written from them alone (`DIR/cells/<task>/<cell>.json`), so that
the merge of shards' records and an unsharded run write the same reports.

A record holds one (task, dimension, level) cell's per-episode successes with what made them: the policy, the seed,
the episodes and the env's settings. The records of one DIR must agree on all of these but the cell's own task and
perturbation (`identity`); the reports pool and pair their episodes:

- the table: per task and level (and over levels, and over tasks) the success rate of the in-distribution cell (ID)
  and of each dimension's, with the Wilson 95 % interval, and Avg., the mean of the perturbed columns as the paper's;
  a pooled cell needs every task and level it pools recorded, else it reads "–";
- the paired test: per dimension and level, over the tasks recorded both ways, episode k perturbed against episode k
  unperturbed (one seed, one scene): the episodes solved only unperturbed, only perturbed, and the exact McNemar p.
"""

import json
import math
import statistics
import textwrap
from dataclasses import asdict
from pathlib import Path

from lerobot.envs.configs import EnvConfig

from lerobot_policy_jepawam.cli.common import fail, saved_figure
from lerobot_policy_jepawam.cli.significance import mcnemar, wilson
from lerobot_policy_jepawam.data.files import TEMPORARY
from lerobot_policy_jepawam.sim.config import JepaWamFetchEnvConfig  # noqa: F401  (registers jepawam_fetch)
from lerobot_policy_jepawam.sim.metaworld import JepaWamMetaworldEnvConfig
from lerobot_policy_jepawam.sim.tasks import PERTURBATIONS

COLUMNS = dict(zip(PERTURBATIONS, ("Cam.", "Rob.", "Lang.", "Lit.", "Back.", "Noi.", "Lay."), strict=True))
IN_DISTRIBUTION = "none"
SHARED = ("policy", "seed", "n_episodes")  # with the env's settings, what every record of one DIR shares
PER_CELL = ("task", "perturbation", "perturbation_level")  # the env settings each cell sets itself


# --- records ------------------------------------------------------------------------------------------------------


def env_settings(env: EnvConfig) -> dict:
    """An env config as a record keeps it: its type and every setting but the features LeRobot derives."""
    return {"type": env.type} | {k: v for k, v in asdict(env).items() if k not in ("features", "features_map")}


def identity(record: dict) -> dict:
    """What the records of one DIR must share: all but the cell's own task and perturbation."""
    return {k: record[k] for k in SHARED} | {"env": {k: v for k, v in record["env"].items() if k not in PER_CELL}}


def read_records(out: Path) -> dict[Path, dict]:
    """Every complete record under `out`/cells (a record is written whole or not at all)."""
    paths = sorted((Path(out) / "cells").glob("*/*.json"))
    return {path: json.loads(path.read_text()) for path in paths if TEMPORARY not in path.name}


def _differences(got: dict, expected: dict) -> str:
    def flat(ident):
        return {k: ident[k] for k in SHARED} | {f"env.{k}": v for k, v in ident["env"].items()}

    got, expected = flat(got), flat(expected)
    keys = [k for k in dict.fromkeys([*expected, *got]) if got.get(k) != expected.get(k)]
    return ", ".join(f"{k} {got.get(k)!r} against {expected.get(k)!r}" for k in keys)


def check_records(records: dict[Path, dict], expected: dict | None, source: str) -> None:
    """Fail naming the first record whose identity is not `expected` (None: the first record's)."""
    for path, record in records.items():
        if expected is None:
            expected, source = identity(record), str(path)
        elif identity(record) != expected:
            fail(f"{path} is a record of another sweep than {source}: {_differences(identity(record), expected)}. "
                 "One --output_dir holds the cells of one policy, --seed, --eval.n_episodes and env settings: "
                 "choose another --output_dir")


def _order(record: dict) -> tuple:
    dimension = record["dimension"]
    return record["task"], -1 if dimension == IN_DISTRIBUTION else PERTURBATIONS.index(dimension), record["level"]


# --- the table and the paired test -------------------------------------------------------------------------------


def stat(successes: int, n: int) -> dict:
    """A success rate (%) with its Wilson 95 % interval."""
    low, high = wilson(successes, n)
    return {"successes": successes, "n": n, "pc": 100.0 * successes / n, "low": 100.0 * low, "high": 100.0 * high}


def _pooled(by: dict, tasks: list[str], dimension: str, levels: list[int]) -> dict | None:
    got = [by.get((task, dimension, level)) for task in tasks for level in levels]
    if not got or None in got:
        return None
    return stat(sum(sum(r["successes"]) for r in got), sum(len(r["successes"]) for r in got))


def table_rows(by: dict, tasks: list[str], levels: list[int]) -> list[dict]:
    """Rows of the paper's table: per task and level, then over levels, then (with several tasks) over tasks."""
    rows = []
    level_sets = [[level] for level in levels] + ([levels] if len(levels) > 1 else [])
    for group in [[task] for task in tasks] + ([tasks] if len(tasks) > 1 else []):
        for pick in level_sets or [[]]:
            row = {"task": group[0] if len(group) == 1 else "all tasks",
                   "level": "all" if len(pick) > 1 else "–" if not pick else str(pick[0]),
                   "ID": _pooled(by, group, IN_DISTRIBUTION, [0])}
            row |= {dimension: _pooled(by, group, dimension, pick) for dimension in PERTURBATIONS}
            perturbed = [row[dimension] for dimension in PERTURBATIONS if row[dimension]]
            average = None
            if perturbed:  # the mean of the columns, as the paper's; the interval: the pooled episodes'
                pooled = stat(sum(p["successes"] for p in perturbed), sum(p["n"] for p in perturbed))
                average = pooled | {"pc": statistics.mean(p["pc"] for p in perturbed)}
            rows.append(row | {"Avg.": average})
    return rows


def paired(by: dict, tasks: list[str], dimensions: list[str], levels: list[int]) -> list[dict]:
    """Per dimension and level, pooled over the tasks recorded both ways: each perturbed episode against the
    unperturbed episode of its seed."""
    rows = []
    for dimension in dimensions:
        for level in levels:
            common = [t for t in tasks if (t, dimension, level) in by and (t, IN_DISTRIBUTION, 0) in by]
            if not common:
                continue
            plain = [s for t in common for s in by[t, IN_DISTRIBUTION, 0]["successes"]]
            perturbed = [s for t in common for s in by[t, dimension, level]["successes"]]
            only_plain, only_perturbed, p = mcnemar(plain, perturbed)
            rows.append({"dimension": dimension, "level": level, "tasks": len(common), "episodes": len(plain),
                         "solved_unperturbed_only": only_plain, "solved_perturbed_only": only_perturbed,
                         "mcnemar_p": p})
    return rows


def markdown(summary: dict) -> str:
    def fmt(got):
        return "–" if got is None else f"{got['pc']:.1f} [{got['low']:.0f}–{got['high']:.0f}]"

    head = ["Task", "Level", "ID", *COLUMNS.values(), "Avg."]
    lines = [f"`{summary['policy']}` ({summary['policy_type']}) on `--env.type={summary['env']['type']}`, "
             f"{summary['n_episodes']} episode{'s' * (summary['n_episodes'] != 1)} per task and cell from seed "
             f"{summary['seed']}.", "",
             "Success rate (%) [Wilson 95 % interval]. Avg. is the mean of the perturbed columns (its interval the "
             "pooled episodes'); – : not recorded.", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in summary["table"]:
        cells = [row["task"], row["level"], fmt(row["ID"]), *(fmt(row[d]) for d in PERTURBATIONS), fmt(row["Avg."])]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Paired against the unperturbed episodes (episode k of every cell starts from the same seed, so "
              "meets the same scene), pooled over tasks:", "",
              "| Dimension | Level | Tasks | Episode pairs | Solved unperturbed only | Solved perturbed only "
              "| Exact McNemar p |", "|---|---|---|---|---|---|---|"]
    lines += [f"| {COLUMNS[r['dimension']]} | {r['level']} | {r['tasks']} | {r['episodes']} | "
              f"{r['solved_unperturbed_only']} | {r['solved_perturbed_only']} | {r['mcnemar_p']:.2g} |"
              for r in summary["paired"]]
    return "\n".join(lines) + "\n"


# --- figures -------------------------------------------------------------------------------------------------------


def _bars(ax, xs: list[float], stats: list[dict], width: float, **style) -> None:
    errors = [[s["pc"] - s["low"] for s in stats], [s["high"] - s["pc"] for s in stats]]
    drawn = ax.bar(xs, [s["pc"] for s in stats], width, yerr=errors, capsize=1.5, error_kw={"elinewidth": 0.6},
                   **style)
    ax.bar_label(drawn, fmt="%.0f", fontsize=6, padding=4)


def bar_chart(rows: list[dict], levels: list[int], n_episodes: int, path: Path) -> None:
    """Per task (and over tasks): the in-distribution bar, then per dimension a bar per level, with intervals."""
    from matplotlib import colormaps

    groups = list(dict.fromkeys(row["task"] for row in rows))
    ncols = min(2, len(groups))
    width = 0.8 / max(1, len(levels))
    with saved_figure(path, nrows=math.ceil(len(groups) / ncols), ncols=ncols, squeeze=False, sharey=True,
                      figsize=(6.5 * ncols, 3.4 * math.ceil(len(groups) / ncols))) as (_, axes):
        for ax, group in zip(axes.flat, groups, strict=False):
            mine = {row["level"]: row for row in rows if row["task"] == group}
            if (plain := next(iter(mine.values()))["ID"]) is not None:
                _bars(ax, [0], [plain], 0.6, color="0.35", label="in-distribution")
            for i, level in enumerate(levels):
                row = mine[str(level)]
                swept = [(x - 0.4 + width * (i + 0.5), row[d]) for x, d in enumerate(PERTURBATIONS, 1) if row[d]]
                if swept:
                    _bars(ax, [x for x, _ in swept], [s for _, s in swept], width, label=f"level {level}",
                          color=colormaps["viridis"](0.2 + 0.6 * i / max(1, len(levels) - 1)))
            ax.set_xticks(range(len(PERTURBATIONS) + 1), ["ID", *COLUMNS.values()])
            ax.set_ylim(0, 115)
            ax.set_title(f"{group} ({n_episodes} episodes per task and bar, Wilson 95 % intervals)", fontsize=8)
            ax.grid(axis="y", alpha=0.3)
            ax.set_ylabel("success (%)")
            ax.legend(fontsize=6, loc="upper right")
        for ax in axes.flat[len(groups):]:
            ax.axis("off")


def cell_env_config(settings: dict, task: str, dimension: str | None, level: int) -> EnvConfig:
    """The env config a record's settings describe, for `task` under (dimension, level)."""
    kwargs = {k: v for k, v in settings.items() if k != "type"}
    return EnvConfig.get_choice_class(settings["type"])(**kwargs | {
        "task": task, "perturbation": dimension, "perturbation_level": level})


def first_frame(env_cfg: EnvConfig, task: str, seed: int):
    """The front view after reset(seed) -> (frame uint8 HxWx3, the instruction)."""
    if isinstance(env_cfg, JepaWamMetaworldEnvConfig):
        from lerobot_policy_jepawam.sim import metaworld_perturbations

        return metaworld_perturbations.first_frame(env_cfg, task, seed)
    from lerobot_policy_jepawam.sim.fetch_env import FetchLanguageEnv

    env = FetchLanguageEnv(task=task, **env_cfg.gym_kwargs)
    obs, info = env.reset(seed=seed)
    env.close()
    return obs["pixels"]["front"], info["task"]


def frame_grid(settings: dict, task: str, dimensions: list[str], levels: list[int], seed: int, path: Path) -> None:
    """The first frame of every (dimension, level) of `task` at `seed`, the unperturbed frame in the first column."""
    def frame(dimension, level):
        return first_frame(cell_env_config(settings, task, dimension, level), task, seed)

    reference, instruction = frame(None, 1)
    with saved_figure(path, dpi=110, nrows=len(dimensions), ncols=len(levels) + 1, squeeze=False,
                      figsize=(2.1 * (len(levels) + 1), 2.3 * len(dimensions))) as (fig, axes):
        for row, dimension in zip(axes, dimensions, strict=True):
            cells = [(reference, instruction, "in-distribution")]
            cells += [(*frame(dimension, level), f"{dimension} {level}") for level in levels]
            for ax, (image, text, title) in zip(row, cells, strict=True):
                ax.imshow(image)
                ax.set_xticks([]), ax.set_yticks([])
                caption = title + ("\n" + textwrap.fill(f'"{text}"', 30) if dimension == "language" else "")
                ax.set_title(caption, fontsize=6.5)
        fig.suptitle(f"{task}, seed {seed}", fontsize=9)


# --- all of it -----------------------------------------------------------------------------------------------------


def summarize(records: dict[Path, dict]) -> dict:
    """The records -> the table, the paired test and everything `robustness.json` holds."""
    cells = sorted(records.values(), key=_order)
    by = {(r["task"], r["dimension"], r["level"]): r for r in cells}
    tasks = list(dict.fromkeys(r["task"] for r in cells))
    levels = sorted({r["level"] for r in cells} - {0})
    dimensions = [d for d in PERTURBATIONS if any(r["dimension"] == d for r in cells)]
    seconds = [r["seconds"] for r in cells]
    return identity(cells[0]) | {
        "policy_type": cells[0]["policy_type"], "tasks": tasks, "dimensions": dimensions, "levels": levels,
        "seconds_per_cell": {"median": statistics.median(seconds), "min": min(seconds), "max": max(seconds)},
        "table": table_rows(by, tasks, levels), "paired": paired(by, tasks, dimensions, levels), "cells": cells}


def write_reports(out: Path) -> dict:
    """robustness.json, .md, .png and perturbations.png from every record under `out` -> the summary."""
    out = Path(out)
    records = read_records(out)
    if not records:
        fail(f"no records under {out / 'cells'}: run the sweep (or its shards) into this --output_dir first")
    check_records(records, None, "")
    summary = summarize(records)
    (out / "robustness.json").write_text(json.dumps(summary, indent=1) + "\n")
    (out / "robustness.md").write_text(markdown(summary))
    bar_chart(summary["table"], summary["levels"], summary["n_episodes"], out / "robustness.png")
    if summary["dimensions"]:
        frame_grid(summary["env"], summary["tasks"][0], summary["dimensions"], summary["levels"], summary["seed"],
                   out / "perturbations.png")
    return summary
