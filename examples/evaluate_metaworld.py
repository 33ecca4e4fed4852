"""Evaluate a policy on LeRobot's MetaWorld with lerobot-eval's own loop, and print success per task and difficulty.

    python examples/evaluate_metaworld.py --policy.path=outputs/jepa_wam_mt10/checkpoints/last/pretrained_model \
        --policy.deploy_only=true

The defaults are README's MT10 evaluation: LeRobot's env at its stock render (`--env.type=metaworld`), the ten MT10
tasks, 50 episodes each, 10 at a time. Every lerobot-eval flag applies: `--env.task` takes MetaWorld v3 task names and
the groups easy, medium, hard, very_hard and mt10; `--env.type=jepawam_metaworld` is the same env rendered at 128 px
without shadows, the CPU quickstart's frames (train at the render you evaluate at). `--output_dir` receives LeRobot's
eval_info.json and videos.
"""

import json
import sys

from lerobot.configs.eval import EvalPipelineConfig
from lerobot.envs.metaworld import DIFFICULTY_TO_TASKS
from lerobot.scripts.lerobot_eval import eval_main
from lerobot.utils.utils import init_logging

from lerobot_policy_jepawam.cli.common import parse
from lerobot_policy_jepawam.sim.metaworld import metaworld_tasks

DEFAULTS = {"--env.type": "metaworld", "--env.task": "mt10", "--eval.n_episodes": "50", "--eval.batch_size": "10",
            "--output_dir": "outputs/eval/metaworld_mt10"}


def config() -> EvalPipelineConfig:
    """lerobot-eval's config from the command line (it reads `--policy.*` from there), with the defaults above."""
    given = {arg.split("=", 1)[0] for arg in sys.argv[1:]}
    cfg = parse(EvalPipelineConfig, [f"{k}={v}" for k, v in DEFAULTS.items() if k not in given] + sys.argv[1:])
    # LeRobot's env knows its difficulty groups but not MT10; spelt out, each task is reported on its own.
    cfg.env.task = ",".join(metaworld_tasks(cfg.env.task))
    return cfg


def pooled(rows: list[dict]) -> dict:
    episodes = sum(row["n_episodes"] for row in rows)
    return {"pc_success": sum(row["pc_success"] * row["n_episodes"] for row in rows) / episodes, "n_episodes": episodes}


def main() -> dict:
    """Evaluate -> {task or difficulty: {"pc_success", "n_episodes"}}, as printed."""
    init_logging()
    cfg = config()
    eval_main(cfg)
    per_task = json.loads((cfg.output_dir / "eval_info.json").read_text())["per_group"]
    table = {task: pooled([per_task[task]]) for task in cfg.env.task.split(",")}
    for difficulty, tasks in DIFFICULTY_TO_TASKS.items():
        if rows := [per_task[task] for task in tasks if task in per_task]:
            table[difficulty] = pooled(rows)
    table["all"] = pooled(list(per_task.values()))
    for name, row in table.items():
        print(f"{name:<28}{row['pc_success']:6.1f} % success of {row['n_episodes']} episodes")
    return table


if __name__ == "__main__":
    main()
