"""Several `lerobot-train` runs' training losses in one figure, a panel per run (docs/metaworld.md's rows).

    python benchmarks/training_losses.py --output docs/metaworld_losses.png \
        "jepa_wam=outputs/quickstart_metaworld/train.log" "ACT=outputs/metaworld_act/train.log"

Each panel draws every loss its run logs (`loss`, and jepa_wam's `action_loss` and `transition_loss`) on a log
scale, against the optimizer step: a log's n-th record is step n × its `log_freq`, since lerobot-train prints step
1025 as "step:1K".
"""

import argparse
import re
from pathlib import Path

from lerobot_policy_jepawam.cli.common import saved_figure
from lerobot_policy_jepawam.cli.quickstart import logged_losses


def losses(log: str) -> tuple[list[int], dict[str, list[float]]]:
    """The steps of a lerobot-train log's records and each loss term's value at them, at the log's own log_freq."""
    steps, terms = logged_losses(log, int(re.search(r"'log_freq': (\d+)", log)[1]))
    if not steps:
        raise ValueError("no training records with a loss in the log")
    return steps, terms


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+", help="NAME=LOG: a panel's title and its lerobot-train log (the last =)")
    parser.add_argument("--output", type=Path, required=True)
    args = parser.parse_args()
    if bad := [run for run in args.runs if "=" not in run]:
        parser.error(f"{bad[0]!r}: give each run as NAME=LOG")
    runs = [run.rsplit("=", 1) for run in args.runs]
    with saved_figure(args.output, figsize=(3.2 * len(runs), 3.2), ncols=len(runs),
                      squeeze=False) as (_, axes):
        for ax, (name, path) in zip(axes[0], runs, strict=True):
            steps, terms = losses(Path(path).read_text())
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
