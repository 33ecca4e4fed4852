"""MetaWorld-Plus: the MT10 table's checkpoints under LIBERO-Plus's seven perturbation dimensions, beside the paper's
LIBERO-Plus ablation (docs/robustness.md's MetaWorld table).

    MUJOCO_GL=egl python -m benchmarks.metaworld_robustness --mt10_dir=outputs/mt10 \
        [--rows=jepa_wam,jepa_wam_lambda0,act]

Each row is a checkpoint of the MT10 table (`python -m benchmarks.metaworld_mt10`, trained again from its record where
`--mt10_dir` lacks it, and checked against the recorded digest). It is swept by `jepawam-robustness
--env.type=jepawam_metaworld` on the MT10 tasks jepa_wam solves at least 80 % of the time unperturbed (its MT10
record), 20 episodes per task and cell from the MT10 eval seed: every dimension at level 3, and camera and light at
every level 1-5. Every row meets the same scenes and the same sampling seed in every cell, so rows pair with each
other as each cell pairs with the unperturbed one.

It resumes: each cell's record joins the repo's record (--record, docs/metaworld_robustness.json) as each task's
cells finish. The rows are trained first, then swept stage by stage, every task and row in a stage before the next:
robot init and background at level 3 (the paper's comparison), the other five at level 3, then camera and light at
levels 1-5. A rerun, on this machine or a new one, evaluates only the cells missing from it.
`--mt10_dir`/robustness_table.md holds every row's LIBERO-Plus-shaped table, the paired tests between rows and each
task's cells, with whatever is recorded so far.
"""

import argparse
import json
import statistics
from pathlib import Path

from lerobot_policy_jepawam.cli.common import BIN, run_cli
from lerobot_policy_jepawam.cli.quickstart import EVAL_SEED
from lerobot_policy_jepawam.cli.robustness import Cell
from lerobot_policy_jepawam.cli.robustness_reports import stat
from lerobot_policy_jepawam.cli.significance import mcnemar
from lerobot_policy_jepawam.sim.tasks import PERTURBATIONS

from . import metaworld_mt10 as mt10

RECORD = Path(__file__).parents[1] / "docs" / "metaworld_robustness.json"
ROWS = ("jepa_wam", "jepa_wam_lambda0", "act")
EPISODES = 20
SOLVED = 0.8  # a task is swept where jepa_wam's MT10 row solves at least this share unperturbed
# The paper's comparison first: JEPA-WAM's gain on λ_wm = 0 sits in robot init and background, so every row has those
# over every task, then the other five at level 3 (the headline table), then camera and light at every level.
GAINS = ("robot", "background")
SWEEPS = ((",".join(GAINS), "3"), (",".join(d for d in PERTURBATIONS if d not in GAINS), "3"),
          ("camera,light", "1,2,3,4,5"))
LEVEL_3 = [("none", 0), *((d, 3) for d in PERTURBATIONS)]  # the headline table's cells, ID first
COLUMNS = dict(zip(PERTURBATIONS, ("Cam.", "Rob.", "Lang.", "Lit.", "Back.", "Noi.", "Lay."), strict=True))
PAPER = {  # Table "Category-wise ablation on LIBERO-Plus", in COLUMNS' order, then Avg.
    "JEPA-WAM": (79.2, 59.2, 68.2, 93.3, 94.6, 83.6, 76.1, 79.2),
    "b. V-JEPA only": (78.7, 40.9, 70.9, 96.7, 84.1, 88.3, 79.3, 77.0),
}


def swept_tasks(mt10_record: dict) -> list[str]:
    return [task for task, got in mt10_record["jepa_wam"]["tasks"].items()
            if sum(got["successes"]) >= SOLVED * len(got["successes"])]


def cell_key(task: str, dimension: str, level: int) -> str:
    """A cell's name in the record: its CLI record's path under `cells/`."""
    return f"{task}/{Cell(task, dimension, level).name}"


def restore(row_record: dict, out: Path, checkpoint: Path) -> None:
    """The row's recorded cells as the CLI's records under `out`, naming this machine's copy of the checkpoint (its
    digest checked against the recorded one), so that the CLI resumes after them."""
    for key, record in row_record.items():
        path = out / "cells" / f"{key}.json"
        if not path.is_file():
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(record | {"policy": str(checkpoint.resolve())}, indent=1) + "\n")


def sweep(rows: list[str], tasks: list[str], root: Path, record: dict, record_path: Path) -> None:
    """Each sweep stage task by task, every row on a task, each (row, task)'s cells joining the record and the table as
    they finish."""
    for row in rows:
        restore(record.setdefault(row, {}), root / row / "robustness", root / row / mt10.CHECKPOINT)
    for dimensions, levels in SWEEPS:
        for task in tasks:  # every row on a task before the next: a cut-off stage still pairs the rows task by task
            for row in rows:
                out, checkpoint = root / row / "robustness", root / row / mt10.CHECKPOINT
                deploy = ["--policy.deploy_only=true"] if row.startswith("jepa_wam") else []
                run_cli([str(BIN / "jepawam-robustness"), "--env.type=jepawam_metaworld", f"--env.task={task}",
                         f"--policy.path={checkpoint}", *deploy, *mt10.EVAL_BATCH[row],
                         f"--eval.n_episodes={EPISODES}", f"--seed={EVAL_SEED}", f"--dimensions={dimensions}",
                         f"--levels={levels}", "--videos_per_cell=0", "--shard=1/1", f"--output_dir={out}"],
                        root / row / "robustness.log")
                for path in sorted((out / "cells" / task).glob("*.json")):
                    got = json.loads(path.read_text())
                    key = cell_key(got["task"], got["dimension"], got["level"])
                    record[row][key] = {k: v for k, v in got.items() if k != "video_paths"}
                mt10.write_record(record_path, record)
                (root / "robustness_table.md").write_text(table(record, rows, tasks))


def successes(row_record: dict, tasks: list[str], dimension: str, level: int) -> list[bool] | None:
    """The episodes of a (dimension, level) over `tasks`, task by task; None until every task has it."""
    got = [row_record.get(cell_key(task, dimension, level)) for task in tasks]
    return None if None in got else [s for r in got for s in r["successes"]]


def table(record: dict, rows: list[str], tasks: list[str]) -> str:
    """Markdown: each row at level 3 over the swept tasks (Wilson 95 % intervals), the paper's rows beside them, each
    row against the first on the same episodes per dimension, and camera and light by level."""
    def fmt(hits):
        if hits is None:
            return "not yet"
        s = stat(sum(hits), len(hits))
        return f"{s['pc']:.0f} [{s['low']:.0f}–{s['high']:.0f}]"

    head = ["row", "ID", *COLUMNS.values(), "Avg."]
    lines = [f"Level 3, {EPISODES} episodes per task and cell over {len(tasks)} tasks ({', '.join(tasks)}), seed "
             f"{EVAL_SEED}; success % [Wilson 95 %]; Avg. is the mean of the seven perturbed columns.", "",
             "| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    for row in rows:
        got = {d: successes(record.get(row, {}), tasks, d, 3) for d in PERTURBATIONS}
        rates = [100 * sum(h) / len(h) for h in got.values() if h]
        average = f"{statistics.mean(rates):.1f}" if len(rates) == len(PERTURBATIONS) else "not yet"
        lines.append(f"| {row} | {fmt(successes(record.get(row, {}), tasks, 'none', 0))} | "
                     + " | ".join(fmt(got[d]) for d in PERTURBATIONS) + f" | {average} |")
    for name, values in PAPER.items():
        lines.append(f"| paper, LIBERO-Plus: {name} | – | " + " | ".join(f"{v:.1f}" for v in values) + " |")
    for other in rows[1:]:
        lines += ["", f"| {rows[0]} against {other}, same episodes | " + " | ".join(
            ["ID", *COLUMNS.values()]) + " |", "|---" * (len(PERTURBATIONS) + 2) + "|"]
        cells = []
        for dimension, level in LEVEL_3:
            a, b = (successes(record.get(r, {}), tasks, dimension, level) for r in (rows[0], other))
            if a is None or b is None:
                cells.append("not yet")
                continue
            only_a, only_b, p = mcnemar(a, b)
            cells.append(f"{only_a} / {only_b}, p {p:.2g}")
        lines.append(f"| solved by {rows[0]} only / by {other} only, exact McNemar p | " + " | ".join(cells) + " |")
    lines += ["", f"Per task, episodes solved of {EPISODES} at level 3 (– not yet):", "",
              "| task | row | ID | " + " | ".join(COLUMNS.values()) + " |", "|---" * (len(PERTURBATIONS) + 3) + "|"]
    for task in tasks:
        for row in rows:
            got = [record.get(row, {}).get(cell_key(task, d, lvl)) for d, lvl in LEVEL_3]
            lines.append(f"| {task} | {row} | " + " | ".join("–" if r is None else str(sum(r["successes"]))
                                                           for r in got) + " |")
    lines += ["", "| row | dimension | " + " | ".join(f"level {lvl}" for lvl in range(1, 6)) + " |",
              "|---" * 7 + "|"]
    for row in rows:
        for dimension in ("camera", "light"):
            lines.append(f"| {row} | {dimension} | " + " | ".join(
                fmt(successes(record.get(row, {}), tasks, dimension, lvl)) for lvl in range(1, 6)) + " |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--mt10_dir", type=Path, default=Path("outputs/mt10"))
    parser.add_argument("--rows", default=",".join(ROWS), help=f"a comma list of {ROWS}, swept in that order")
    parser.add_argument("--record", type=Path, default=RECORD, help="every cell's episodes, kept in git")
    parser.add_argument("--mt10_record", type=Path, default=mt10.RECORD)
    args = parser.parse_args()
    rows = [r.strip() for r in args.rows.split(",") if r.strip()]
    if bad := sorted(set(rows) - set(ROWS)):
        parser.error(f"--rows: unknown {bad}; choose from {ROWS}")
    tasks = swept_tasks(mt10.read_record(args.mt10_record))
    record = mt10.read_record(args.record)
    for row in rows:
        mt10.run(args.mt10_dir, [row], 0.0, args.mt10_record)  # the row's checkpoint, trained again if need be
    sweep(rows, tasks, args.mt10_dir, record, args.record)
    print((args.mt10_dir / "robustness_table.md").read_text())


if __name__ == "__main__":
    main()
