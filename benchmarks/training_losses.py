"""Several `lerobot-train` runs' training losses in one figure, a panel per run (docs/metaworld.md's rows).

    python -m benchmarks.training_losses --output docs/metaworld_losses.png \
        "jepa_wam=outputs/quickstart_metaworld/train/losses.jsonl" "ACT=outputs/metaworld_act/train.log"

Each panel draws every loss its run records (`loss`, and jepa_wam's `action_loss` and `transition_loss`) on a log
scale, against the optimizer step. A `.jsonl` is a jepa_wam run's loss record (`--policy.loss_log`; the quickstart's
is train/losses.jsonl), drawn as the mean of every `--window` steps, as lerobot-train logs them. Any other file is a
lerobot-train log, for a run without the record (LeRobot's own policies, act and diffusion, write none): its n-th
record is step n × its `log_freq`, since lerobot-train prints step 1025 as "step:1K".
"""

import argparse
import re
from pathlib import Path

from lerobot_policy_jepawam.cli.common import saved_figure
from lerobot_policy_jepawam.cli.quickstart import recorded_losses


def logged_losses(log: str) -> tuple[list[int], dict[str, list[float]]]:
    """The steps of a lerobot-train log's records, at the log's own log_freq, and each loss term's value at them."""
    log_freq = int(re.search(r"'log_freq': (\d+)", log)[1])
    records = [dict((name, float(value)) for name, value in re.findall(r"\b((?:\w+_)?loss):([0-9.]+)", m[0]))
               for m in re.finditer(r"step:\S+ .*? loss:[0-9.]+.*", log)]
    return [(n + 1) * log_freq for n in range(len(records))], {name: [record[name] for record in records]
                                                              for name in (records[0] if records else {})}


def losses(path: Path, window: int) -> tuple[list[int], dict[str, list[float]]]:
    """A run's steps and each loss term's value at them, from its loss record (`.jsonl`) or its lerobot-train log."""
    steps, terms = recorded_losses(path, window) if path.suffix == ".jsonl" else logged_losses(path.read_text())
    if not steps:
        raise ValueError(f"{path}: no training losses in it")
    return steps, terms


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+", help="NAME=PATH: a panel's title and its run's loss record (.jsonl) or "
                        "lerobot-train log (the last =)")
    parser.add_argument("--output", type=Path, required=True)
    parser.add_argument("--window", type=int, default=25, help="a loss record's steps drawn as the mean of this many "
                        "(the quickstart's and the MT10 driver's --log_freq)")
    args = parser.parse_args()
    if bad := [run for run in args.runs if "=" not in run]:
        parser.error(f"{bad[0]!r}: give each run as NAME=PATH")
    runs = [run.rsplit("=", 1) for run in args.runs]
    with saved_figure(args.output, figsize=(3.2 * len(runs), 3.2), ncols=len(runs),
                      squeeze=False) as (_, axes):
        for ax, (name, path) in zip(axes[0], runs, strict=True):
            steps, terms = losses(Path(path), args.window)
            for term, values in terms.items():
                if any(values):  # λ_wm = 0 logs a transition loss of 0 it never computed
                    ax.plot(steps, values, label=term)
            ax.set_yscale("log")
            ax.set_title(name, fontsize=9)
            ax.set_xlabel("optimizer step")
            ax.legend(fontsize=7)
        axes[0][0].set_ylabel("training loss")
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
