"""A finished quickstart run's trained and untrained policies on 50 episodes per task at each of two more eval seeds.

    MUJOCO_GL=egl python -m benchmarks.quickstart_seeds --run=outputs/quickstart_metaworld [--seeds=2000,3000]
        [--episodes=50]

The quickstart evaluates each policy on 20 episodes per task at eval seed 1000: what fits its 30 minutes, too few to
tell two rates apart under about 30 points. This evaluates the run's two checkpoints again, with the lerobot-eval env
flags its results.json records (`eval_env_flags`), on `--episodes` episodes per task at each of `--seeds` (the
"2 × 50" of docs/results.md's Fetch tables), and pairs the two policies episode by episode: lerobot-eval seeds
episode i of a seed alike for any policy and batch, so both meet the same scenes.

Each (policy, seed, task) evaluation joins the record (--record, kept in git) as it finishes, beside the digests of
the two checkpoints, so the command resumes, on a new machine too: the quickstart run again there (same command,
same seed) trains the same weights bit for bit on a CPU, and a checkpoint that is not the recorded one is refused.
"""

import argparse
import json
from pathlib import Path

from lerobot_policy_jepawam.cli.significance import mcnemar
from lerobot_policy_jepawam.sim.config import split_tasks

from .metaworld_mt10 import cell, digest, evaluated, read_record, write_record

RECORD = Path(__file__).parents[1] / "docs" / "quickstart_episodes.json"
CHECKPOINTS = {"untrained": "untrained/pretrained_model", "trained": "train/checkpoints/last/pretrained_model"}


def evaluate(checkpoint: Path, env_flags: list[str], task: str, seed: int, episodes: int, out: Path) -> dict:
    """lerobot-eval of one policy on one task at one eval seed -> its successes, episode by episode, and seconds."""
    flags = [f for f in env_flags if not f.startswith("--env.task=")]
    return evaluated(checkpoint, task, ["--policy.deploy_only=true", *flags, f"--env.task={task}",
                                        f"--eval.n_episodes={episodes}", f"--eval.batch_size={min(episodes, 10)}",
                                        f"--seed={seed}", f"--job_name={out.parent.name}_{task}"], out)


def pair_line(label: str, untrained: list[bool], trained: list[bool], per_seed: list[list[bool]]) -> str:
    only_untrained, only_trained, p = mcnemar(untrained, trained)
    seeds = " / ".join(str(sum(s)) for s in per_seed)
    return (f"| {label} | {cell(sum(untrained), len(untrained))} | {cell(sum(trained), len(trained))} | {seeds} "
            f"| {100 * (sum(trained) - sum(untrained)) / len(trained):+.0f} | {only_trained} / {only_untrained} "
            f"| {p:.2g} |")


def run(run_dir: Path, seeds: list[int], episodes: int, record_path: Path) -> str:
    """Every evaluation not yet recorded -> the table."""
    results = run_dir / "results.json"
    if not results.is_file():
        raise SystemExit(f"{results} is missing: run `jepawam-quickstart --output_dir={run_dir}` (with the "
                         "benchmark's --env.type) to the end first")
    summary = json.loads(results.read_text())
    bench, tasks = summary["plan"]["env"]["type"], split_tasks(summary["plan"]["tasks"])
    record = read_record(record_path)
    entry = record.setdefault(bench, {"checkpoints": {}, "eval_env_flags": summary["eval_env_flags"],
                                      "episodes_per_seed": episodes, "episodes": {}})
    if entry["episodes_per_seed"] != episodes:
        raise SystemExit(f"--episodes: {record_path} holds {entry['episodes_per_seed']} episodes per seed for "
                         f"{bench}, not {episodes}")
    for policy, path in CHECKPOINTS.items():
        got = digest(run_dir / path)
        if entry["checkpoints"].setdefault(policy, got) != got:
            raise SystemExit(f"{run_dir / path} ({got[:12]}) is not the {policy} checkpoint whose episodes "
                             f"{record_path} holds ({entry['checkpoints'][policy][:12]}); remove \"{bench}\" from "
                             "it to record this run instead")
    for seed in seeds:
        for task in tasks:
            for policy, path in CHECKPOINTS.items():
                done = entry["episodes"].setdefault(policy, {}).setdefault(str(seed), {})
                if task not in done:
                    done[task] = evaluate(run_dir / path, entry["eval_env_flags"], task, seed, episodes,
                                          run_dir / "eval_seeds" / f"{policy}_{seed}" / task)
                    write_record(record_path, record)
    lines = [f"| task | untrained | trained | trained at seed {' / '.join(map(str, seeds))} | points over untrained "
             "| episodes that differ (trained only / untrained only) | exact McNemar p |", "|---" * 7 + "|"]
    for label, members in [*((task, [task]) for task in tasks), ("**all**", tasks)]:
        per_seed = {policy: [[s for task in members for s in entry["episodes"][policy][str(seed)][task]["successes"]]
                             for seed in seeds] for policy in CHECKPOINTS}
        pooled = {policy: [s for one_seed in runs for s in one_seed] for policy, runs in per_seed.items()}
        lines.append(pair_line(label, pooled["untrained"], pooled["trained"], per_seed["trained"]))
    (run_dir / "seeds_table.md").write_text("\n".join(lines) + "\n")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--run", type=Path, default=Path("outputs/quickstart_metaworld"),
                        help="a finished jepawam-quickstart --output_dir")
    parser.add_argument("--seeds", default="2000,3000", help="eval seeds, a comma list")
    parser.add_argument("--episodes", type=int, default=50, help="per task, policy and seed")
    parser.add_argument("--record", type=Path, default=RECORD, help="each evaluation's episodes, kept in git")
    args = parser.parse_args()
    try:
        seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    except ValueError:
        parser.error(f"--seeds: {args.seeds!r} must be a comma list of integers (e.g. 2000,3000)")
    print(run(args.run, seeds, args.episodes, args.record))


if __name__ == "__main__":
    main()
