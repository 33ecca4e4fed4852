"""The MT10 jepa_wam row on LeRobot's stock MetaWorld render against the fast one it was evaluated on.

    MUJOCO_GL=egl python -m benchmarks.metaworld_render --mt10_dir=outputs/mt10 [--tasks=...] [--episodes=20]
        [--render=stock | --render=SIZExSHADOW]

The fast render (`--env.type=jepawam_metaworld`: 128 px, no shadows) is what the MT10 table and the quickstart use
for speed; the stock one (`--env.type=metaworld`) is what a LeRobot user gets: 480 px with MetaWorld's 4096² shadow
map, which the policy's encoder resizes to its own input. The row's checkpoint (trained on 128-px frames) is
evaluated on the stock env over the first `--episodes` episodes of each task at the MT10 eval seed, and compared with
the same episodes of its MT10 evaluation: lerobot-eval seeds episode i alike at any batch, so the two renders meet
the same scenes and the episodes pair. The default tasks are those the row solves in part and at least half the time
(where a render that hurt would show), and reach, whose goal marker is the smallest thing any MT10 task needs.
Each task's stock evaluation joins the row in the MT10 record (docs/metaworld_mt10.json) as it finishes, so the
command resumes, on a new machine too once `python -m benchmarks.metaworld_mt10` has trained the row again.

`--render=480x0` (a frame side and a shadow-map side, through `--env.type=jepawam_metaworld`) evaluates one of the
stock render's two differences at a time instead: 480 px without shadows, or 128x4096 the fast frame with
MetaWorld's shadow map. `--render=128x0-aliased` is the fast render without MuJoCo's multisampling
(`--env.multisample=false`), what decides that setting's default.
"""

import argparse
from pathlib import Path

from lerobot_policy_jepawam.cli.quickstart import EVAL_SEED
from lerobot_policy_jepawam.cli.significance import mcnemar

from .metaworld_mt10 import CHECKPOINT, RECORD, cell, digest, evaluated, read_record, write_record


def first(successes: list[bool], episodes: int, what: str) -> list[bool]:
    if len(successes) < episodes:
        raise SystemExit(f"{what} holds {len(successes)} episodes, fewer than --episodes={episodes}")
    return successes[:episodes]


def env_flags(render: str) -> list[str]:
    """`stock` or SIZExSHADOW[-aliased] -> lerobot-eval's env flags for that render."""
    if render == "stock":
        return ["--env.type=metaworld"]
    render, aliased = render.removesuffix("-aliased"), render.endswith("-aliased")
    size, _, shadow = render.partition("x")
    if not (size.isdigit() and shadow.isdigit()):
        raise SystemExit(f"--render: {render!r} must be `stock` or SIZExSHADOW[-aliased] (e.g. 480x0, 128x4096, "
                         "128x0-aliased)")
    return ["--env.type=jepawam_metaworld", f"--env.image_size={size}", f"--env.shadow_size={shadow}",
            f"--env.multisample={str(not aliased).lower()}"]


def evaluate(checkpoint: Path, task: str, episodes: int, out: Path, render: str) -> dict:
    """lerobot-eval at `render` (`stock`: LeRobot's own `--env.type=metaworld`, unchanged) -> its successes and
    seconds."""
    return evaluated(checkpoint, task, ["--policy.deploy_only=true", *env_flags(render), f"--env.task={task}",
                                        f"--eval.n_episodes={episodes}", "--eval.batch_size=1",
                                        "--eval.use_async_envs=false", f"--seed={EVAL_SEED}",
                                        f"--job_name={render}_{task}"], out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--mt10_dir", type=Path, default=Path("outputs/mt10"))
    parser.add_argument("--record", type=Path, default=RECORD, help="the MT10 record, which the stock rows join")
    parser.add_argument("--tasks", default="reach-v3,drawer-open-v3,button-press-topdown-v3,window-open-v3")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--render", default="stock", help="`stock` (LeRobot's --env.type=metaworld) or "
                        "SIZExSHADOW[-aliased]")
    args = parser.parse_args()
    env_flags(args.render)
    key = "stock" if args.render == "stock" else f"render_{args.render}"
    record = read_record(args.record)
    row, out = record.get("jepa_wam") or {}, args.mt10_dir / "jepa_wam"
    if not row.get("train") or not (out / CHECKPOINT / "model.safetensors").is_file():
        raise SystemExit(f"{args.record} holds no jepa_wam row trained under {args.mt10_dir}: run "
                         f"python -m benchmarks.metaworld_mt10 --output_dir={args.mt10_dir} --rows=jepa_wam first")
    if digest(out / CHECKPOINT) != row["train"]["checkpoint"]:
        raise SystemExit(f"{out / CHECKPOINT} is not the checkpoint of the recorded jepa_wam row")
    other = "stock render (480 px, shadows)" if key == "stock" else f"render {args.render}"
    lines = [f"| task | fast render (128 px, no shadows) | {other} | episodes that differ (fast only / "
             f"{args.render} only) | exact McNemar p |", "|---|---|---|---|---|"]
    totals = {"fast": [], "other": []}
    for task in [t.strip() for t in args.tasks.split(",") if t.strip()]:
        if task not in row.get("tasks", {}):
            raise SystemExit(f"the recorded jepa_wam row has no fast-render evaluation of {task} yet")
        fast = first(row["tasks"][task]["successes"], args.episodes, f"jepa_wam's {task}")
        if task not in row.setdefault(key, {}):
            row[key][task] = evaluate(out / CHECKPOINT, task, args.episodes, out / f"eval_{key}" / task, args.render)
            write_record(args.record, record)
        other_render = first(row[key][task]["successes"], args.episodes, f"jepa_wam's {key} {task}")
        totals["fast"] += fast
        totals["other"] += other_render
        lines.append(pair_line(task, fast, other_render))
    lines.append(pair_line("**all**", totals["fast"], totals["other"]))
    (out / f"{key}_table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def pair_line(label: str, fast: list[bool], slow: list[bool]) -> str:
    only_fast, only_stock, p = mcnemar(fast, slow)
    return (f"| {label} | {cell(sum(fast), len(fast))} | {cell(sum(slow), len(slow))} | {only_fast} / {only_stock} "
            f"| {p:.2g} |")


if __name__ == "__main__":
    main()
