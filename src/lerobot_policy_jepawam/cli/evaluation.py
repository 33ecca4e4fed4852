"""`lerobot-eval` of a checkpoint, as the quickstart and the benchmarks run it: on the CPU, into a directory of its
own with its log beside it, and read back from its eval_info.json."""

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

from lerobot_policy_jepawam.cli.common import BIN, run_cli


@dataclass(frozen=True)
class Evaluation:
    """What an eval_info.json says, by lerobot-eval's task group (a task of a comma `--env.task`)."""

    pc_success: dict[str, float]
    successes: dict[str, list[bool]]  # episode by episode
    seconds: float  # lerobot-eval's own `eval_s`, all tasks together


def lerobot_eval(checkpoint: Path, flags: list[str], out: Path, resume: bool = False) -> Evaluation:
    """lerobot-eval of `checkpoint` on the CPU with `flags` (env, episodes, seed...) into `out`, its log at
    `out`.log. `resume`: an `out` holding an eval_info.json already is read instead of run again; any other `out`
    (what a run cut short left) is cleared first."""
    info = out / "eval_info.json"
    if not (resume and info.is_file()):
        shutil.rmtree(out, ignore_errors=True)
        out.parent.mkdir(parents=True, exist_ok=True)
        run_cli([str(BIN / "lerobot-eval"), f"--policy.path={checkpoint}", "--policy.device=cpu", *flags,
                 f"--output_dir={out}"], out.with_suffix(".log"))
    found = json.loads(info.read_text())
    successes = {}
    for task in sorted(found["per_task"], key=lambda task: task["task_id"]):  # run in parallel, they end in any order
        successes.setdefault(task["task_group"], []).extend(bool(s) for s in task["metrics"]["successes"])
    return Evaluation({group: got["pc_success"] for group, got in found["per_group"].items()}, successes,
                      found["overall"]["eval_s"])
