"""The MetaWorld quickstart's recipe trained at LeRobot's stock render, evaluated on LeRobot's stock env.

    MUJOCO_GL=egl python -m benchmarks.quickstart_stock --run=outputs/quickstart_metaworld [--task=...]
        [--seed=2000] [--episodes=50]

The quickstart trains and evaluates at the fast render (128 px, no shadows); a LeRobot user evaluates with
`--env.type=metaworld` (480 px with MetaWorld's 4096² shadow map), on which a checkpoint trained at the fast render
loses episodes (docs/metaworld.md). This takes a finished quickstart run and records its demonstrations again from
the same expert seeds through LeRobot's stock env (`jepawam-demos --env.type=metaworld`), then caches and trains
with the run's own backbones, flags, steps and seed, and evaluates on `--task` at eval seed `--seed` on LeRobot's
stock env both this checkpoint and the run's own. Each is paired episode by episode with the run's checkpoint on the
fast render at the same seed, which `python -m benchmarks.quickstart_seeds` has recorded.

Each evaluation joins that record (docs/quickstart_episodes.json, under "metaworld_stock") as it finishes, beside
the stock-trained checkpoint's digest, so the command resumes; training is redone whole if its checkpoint is missing.
"""

import argparse
import json
import shutil
from pathlib import Path

from lerobot_policy_jepawam.cli.quickstart import cache_and_train
from lerobot_policy_jepawam.cli.significance import mcnemar

from .metaworld_mt10 import cell, digest, read_record, write_record
from .quickstart_seeds import CHECKPOINTS, RECORD, evaluate

STOCK_ENV = ["--env.type=metaworld", "--eval.use_async_envs=true"]  # LeRobot's own env, unchanged


def train_at_stock_render(run_dir: Path, out: Path) -> Path:
    """The run's demos, cache and training again, its frames from LeRobot's stock env -> the checkpoint."""
    from lerobot.envs.configs import MetaworldEnv

    from lerobot_policy_jepawam.sim.demos import record_metaworld

    checkpoint = out / CHECKPOINTS["trained"]
    if (checkpoint / "model.safetensors").is_file():
        return checkpoint
    summary = json.loads((run_dir / "results.json").read_text())
    cfg, demos = summary["plan"], summary["demos_per_task"]
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    repo_id, data = "local/jepawam_metaworld_stock", out / "data"
    kept = record_metaworld(MetaworldEnv(task=",".join(demos)), demos, repo_id, data, seed=cfg["seed"])
    print("expert success at the stock render:", kept, flush=True)
    cache_and_train(out, run_dir / "backbones", cfg["policy_flags"], repo_id, data, cfg["steps"], cfg["batch_size"],
                    cfg["seed"])
    return checkpoint


def run(run_dir: Path, out: Path, task: str, seed: int, episodes: int, record_path: Path) -> str:
    record = read_record(record_path)
    fast = record.get("metaworld", {})
    if digest(run_dir / CHECKPOINTS["trained"]) != fast.get("checkpoints", {}).get("trained"):
        raise SystemExit(f"{record_path} holds no fast-render episodes of {run_dir}'s trained checkpoint: run "
                         f"python -m benchmarks.quickstart_seeds --run={run_dir} first")
    baseline = fast["episodes"]["trained"].get(str(seed), {}).get(task)
    if baseline is None or len(baseline["successes"]) != episodes:
        raise SystemExit(f"{record_path} holds no {episodes} fast-render episodes of {task} at seed {seed}")
    stock_trained = train_at_stock_render(run_dir, out)
    entry = record.setdefault("metaworld_stock", {"eval_env_flags": STOCK_ENV, "episodes": {}})
    got = digest(stock_trained)
    if entry.setdefault("checkpoint", got) != got:
        raise SystemExit(f"{stock_trained} is not the stock-trained checkpoint {record_path} holds episodes of")
    cells = {}
    for name, checkpoint in (("fast_trained", run_dir / CHECKPOINTS["trained"]), ("stock_trained", stock_trained)):
        done = entry["episodes"].setdefault(name, {}).setdefault(str(seed), {})
        if task not in done:
            done[task] = evaluate(checkpoint, STOCK_ENV, task, seed, episodes, out / "eval" / f"{name}_{seed}" / task)
            write_record(record_path, record)
        cells[name] = done[task]["successes"]
    lines = [f"| trained at | evaluated at | {task}, seed {seed} | episodes that differ from the first row (its "
             "only / this row's only) | exact McNemar p |", "|---|---|---|---|---|",
             f"| fast render | fast render | {cell(sum(baseline['successes']), episodes)} | | |"]
    for name, label in (("fast_trained", "fast render"), ("stock_trained", "stock render")):
        only_fast, only_this, p = mcnemar(baseline["successes"], cells[name])
        lines.append(f"| {label} | LeRobot's stock env | {cell(sum(cells[name]), episodes)} | {only_fast} / "
                     f"{only_this} | {p:.2g} |")
    (out / "stock_table.md").write_text("\n".join(lines) + "\n")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--run", type=Path, default=Path("outputs/quickstart_metaworld"),
                        help="a finished jepawam-quickstart --env.type=metaworld --output_dir")
    parser.add_argument("--out", type=Path, help="the stock-render run's files; default <run>_stock")
    parser.add_argument("--task", default="button-press-topdown-v3", help="the one task evaluated")
    parser.add_argument("--seed", type=int, default=2000, help="an eval seed quickstart_seeds.py has recorded")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--record", type=Path, default=RECORD, help="the quickstart's episodes, kept in git")
    args = parser.parse_args()
    out = args.out or args.run.with_name(args.run.name + "_stock")
    print(run(args.run, out, args.task, args.seed, args.episodes, args.record))


if __name__ == "__main__":
    main()
