"""λ_wm with a target that means something: MT10 at λ_wm = 0.5 and 0 with a MetaWorld-pretrained stand-in V-JEPA as
both encoder and target, several training seeds each (docs/metaworld.md's λ_wm table).

    MUJOCO_GL=egl python -m benchmarks.metaworld_lambda --mt10_dir=outputs/mt10 --output_dir=outputs/mt10_lambda \
        [--seeds=1,2,3] [--steps=5060] [--encoder_steps=2000]

The stages, each kept under --output_dir and skipped when it is there:

- the encoder: MetaWorld's experts on MT10 and sweep-into-v3, 15 rollouts each at seed 7, which neither the MT10
  demonstrations (seed 1) nor any evaluation (seed 1000) uses, and `jepawam-pretrain-encoder` on their frames for
  --encoder_steps (2,000: the better of the two lengths docs/diagnostics.md probes), as docs/metaworld.md's recipe;
- its feature cache of the MT10 demonstrations (`python -m benchmarks.metaworld_mt10`'s, recorded first where
  --mt10_dir lacks them), beside the MT10 rows' stand-in Qwen;
- for each seed, the MT10 driver's `jepa_wam` (λ_wm = 0.5) and `jepa_wam_lambda0` rows on that encoder, trained with
  lerobot-train's `--seed` for the same --steps (5,060: the random stand-in's jepa_wam row), each evaluated on MT10
  as the MT10 rows are: 50 episodes per task at eval seed 1000, LeRobot's protocol.

What the table is made of lives in the repo (--record, docs/metaworld_lambda.json), written as each part finishes:
the encoder's recipe, loss and digest, and per seed the MT10 record's own shape (each row's training and episodes).
A rerun, here or on a new machine, goes on where it stopped; a row trained again must give its recorded weights,
which it does on a CPU of the kind that recorded it. table.md: per seed and pooled, both rows' successes, the paired
exact McNemar between them, beside the random stand-in's MT10 rows.
"""

import argparse
import hashlib
from pathlib import Path

import torch

from lerobot_policy_jepawam.cli.common import BIN
from lerobot_policy_jepawam.cli.quickstart import QWEN_DIR, VJEPA_FILE
from lerobot_policy_jepawam.cli.significance import mcnemar
from lerobot_policy_jepawam.sim.metaworld import metaworld_tasks

from . import metaworld_mt10 as mt10

RECORD = Path(__file__).parents[1] / "docs" / "metaworld_lambda.json"
ROWS = ("jepa_wam", "jepa_wam_lambda0")
LABELS = {"jepa_wam": "λ_wm = 0.5", "jepa_wam_lambda0": "λ_wm = 0"}
ENCODER_TASKS, ENCODER_ROLLOUTS, ENCODER_SEED = "mt10,sweep-into-v3", 15, 7


def pretrain_encoder(root: Path, steps: int) -> dict:
    """The MetaWorld stand-in at `root/backbones/VJEPA_FILE` -> its recipe, final loss and digest."""
    demos, out = root / "encoder_demos", root / "backbones" / VJEPA_FILE
    mt10.done(root / "encoder_demos.json", lambda: mt10.timed([
        str(BIN / "jepawam-demos"), "--env.type=jepawam_metaworld", f"--env.task={ENCODER_TASKS}",
        f"--num_episodes={ENCODER_ROLLOUTS}", f"--seed={ENCODER_SEED}", f"--root={demos}"], root / "encoder_demos.log"))
    flags = [f"--dataset.root={demos}", f"--dataset.repo_id={mt10.BENCH.repo_id}",
             "--camera_keys=[observation.image]", "--future_offset=32", f"--steps={steps}", "--seed=0"]

    def pretrain() -> dict:
        out.parent.mkdir(parents=True, exist_ok=True)
        got = mt10.timed([str(BIN / "jepawam-pretrain-encoder"), *flags, f"--output={out}"], root / "encoder.log")
        loss = torch.load(out, map_location="cpu", weights_only=False)["loss"]
        return got | {"demos": f"{ENCODER_TASKS}, {ENCODER_ROLLOUTS} rollouts each at seed {ENCODER_SEED}",
                      "flags": flags, "loss": round(float(loss), 4),
                      "sha256": hashlib.sha256(out.read_bytes()).hexdigest()}

    return mt10.done(root / "encoder.json", pretrain)


def prepare(mt10_dir: Path, root: Path, encoder_steps: int) -> dict:
    """The MT10 demonstrations and Qwen (the MT10 driver's), this driver's encoder and its feature cache -> the
    encoder's record."""
    mt10.prepare_demos(mt10.demos_config(mt10_dir), mt10_dir)
    encoder = pretrain_encoder(root, encoder_steps)
    for shared in (root / "data", root / "backbones" / QWEN_DIR):
        if not shared.exists():
            shared.parent.mkdir(parents=True, exist_ok=True)
            shared.symlink_to((mt10_dir / shared.relative_to(root)).resolve(), target_is_directory=True)
    mt10.cache_features(root)
    return encoder


def seed_dir(root: Path, seed: int) -> Path:
    """A seed's rows live in their own folder, which sees the shared demonstrations, backbones and cache as the MT10
    driver's rows see theirs."""
    out = root / f"seed{seed}"
    out.mkdir(exist_ok=True)
    for shared in ("data", "backbones", "features"):
        if not (out / shared).exists():
            (out / shared).symlink_to((root / shared).resolve(), target_is_directory=True)
    return out


def run(mt10_dir: Path, root: Path, seeds: list[int], steps: int, encoder_steps: int, record_path: Path,
        tasks: str = "mt10") -> str:
    """Every stage not yet done -> the table."""
    root.mkdir(parents=True, exist_ok=True)
    record = mt10.read_record(record_path)
    encoder = prepare(mt10_dir, root, encoder_steps)
    if record.setdefault("encoder", encoder)["sha256"] != encoder["sha256"]:
        raise SystemExit(f"{root / 'backbones' / VJEPA_FILE} is not the recorded encoder "
                         f"({record['encoder']['sha256'][:12]}); remove \"encoder\" and the seeds from "
                         f"{record_path} to run anew")
    task_list, random_rows = metaworld_tasks(tasks), mt10.read_record(mt10.RECORD)
    for seed in seeds:
        runs = record.setdefault("seeds", {}).setdefault(str(seed), {})
        out = seed_dir(root, seed)
        for row in ROWS:
            entry = runs.setdefault(row, {"train": None, "tasks": {}})
            entry["train"] = mt10.trained(row, out, 0.0, runs, steps, seed)
            mt10.write_record(record_path, record)
            for task in task_list:
                if task not in entry["tasks"]:
                    entry["tasks"][task] = mt10.evaluate(row, task, out)
                    mt10.write_record(record_path, record)
            (root / "table.md").write_text(table(record, task_list, random_rows))
    return (root / "table.md").read_text()


def episodes(runs: dict, row: str, tasks: list[str]) -> list[bool] | None:
    """A row's episodes over `tasks` in order, or None until every task is evaluated."""
    got = runs.get(row, {}).get("tasks", {})
    return [s for t in tasks for s in got[t]["successes"]] if all(t in got for t in tasks) else None


def table(record: dict, tasks: list[str], mt10_record: dict) -> str:
    """Markdown: per seed, pooled over the seeds and for the random stand-in's MT10 rows, both rows' successes and
    the paired test between them; then each seed's training."""
    lines = ["| encoder, training seed | λ_wm = 0.5 | λ_wm = 0 | solved by 0.5 only / by 0 only | exact McNemar p |",
             "|---|---|---|---|---|"]
    pooled, pooled_seeds = {row: [] for row in ROWS}, 0

    def line(label: str, half: list[bool] | None, zero: list[bool] | None) -> None:
        cells = [mt10.cell(sum(e), len(e)) if e else "not yet" for e in (half, zero)]
        test = "| | |"
        if half and zero:
            only_half, only_zero, p = mcnemar(half, zero)
            test = f"| {only_half} / {only_zero} | {p:.2g} |"
        lines.append(f"| {label} | " + " | ".join(cells) + f" {test}")

    for seed, runs in sorted(record.get("seeds", {}).items(), key=lambda kv: int(kv[0])):
        half, zero = (episodes(runs, row, tasks) for row in ROWS)
        line(f"MetaWorld-pretrained, seed {seed}", half, zero)
        if half and zero:
            pooled["jepa_wam"] += half
            pooled["jepa_wam_lambda0"] += zero
            pooled_seeds += 1
    line(f"**MetaWorld-pretrained, {pooled_seeds} seeds pooled**", pooled["jepa_wam"] or None,
         pooled["jepa_wam_lambda0"] or None)
    line("random stand-in (the MT10 table's rows), seed 1", *(episodes(mt10_record, row, tasks) for row in ROWS))
    lines += ["", "| seed | row | steps | training wall time |", "|---|---|---|---|"]
    for seed, runs in sorted(record.get("seeds", {}).items(), key=lambda kv: int(kv[0])):
        for row in ROWS:
            if got := runs.get(row, {}).get("train"):
                lines.append(f"| {seed} | {LABELS[row]} | {got['steps']} | {got['train_minutes']} min |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--mt10_dir", type=Path, default=Path("outputs/mt10"))
    parser.add_argument("--output_dir", type=Path, default=Path("outputs/mt10_lambda"))
    parser.add_argument("--seeds", default="1,2,3", help="lerobot-train's --seed for each pair of rows")
    parser.add_argument("--steps", type=int, default=5060, help="every row's training steps")
    parser.add_argument("--encoder_steps", type=int, default=2000)
    parser.add_argument("--record", type=Path, default=RECORD, help="the encoder and every seed's rows, kept in git")
    args = parser.parse_args()
    try:
        seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    except ValueError:
        parser.error(f"--seeds: {args.seeds!r} must be a comma list of integers (e.g. 1,2,3)")
    print(run(args.mt10_dir, args.output_dir, seeds, args.steps, args.encoder_steps, args.record))


if __name__ == "__main__":
    main()
