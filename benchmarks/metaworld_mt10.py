"""jepa_wam beside LeRobot's `act` and `diffusion` on MetaWorld's MT10 (docs/metaworld.md's MT10 table).

    MUJOCO_GL=egl python -m benchmarks.metaworld_mt10 --output_dir=outputs/mt10 [--rows=jepa_wam,act] [--budget_min=45]
        [--steps=diffusion=430]

Every row trains on the same demonstrations (MetaWorld's experts through LeRobot's env, the first 50 successful
rollouts of each task at seed 1, as the hub dataset holds 50) for the same training wall time on this machine, and
is evaluated by lerobot-eval on each task: 50 episodes at eval seed 1000, 500-step episodes that end on success,
rendered as the quickstart renders (`--env.type=jepawam_metaworld`, 128 px, no shadows). A row's steps are its
budget over its own time per step, measured on a 100-step run first, or given (--steps) to repeat a row on a
machine of another speed. Each row keeps its policy's learning-rate schedule: ACT's is constant, diffusion's cosine
decay spans its run, and the tiny preset's decays over 3,000 steps and then holds its floor (5e-5) for the rest.
The rows:

- `jepa_wam`: the quickstart's MetaWorld policy (tiny preset, random stand-in V-JEPA, chunk 16 re-planned every 8
  steps, δ = 32) at batch 32;
- `jepa_wam_lambda0`: the same with `--policy.transition_loss_weight=0`, the paper's "V-JEPA only";
- `act`, `diffusion`: LeRobot's defaults (batch 8) but what the machine forces: no downloaded backbone weights (a
  ResNet-18 from scratch, with the group norm the original Diffusion Policy pairs with one), and diffusion samples
  with DDIM in 10 steps, Diffusion Policy's own real-robot setting, instead of DDPM's 100: at 100 a 500-step
  episode takes 13 min here, so a row's 500 episodes would take days. They train on the demonstrations less
  `observation.environment_state`, which LeRobot's env never hands a policy. Diffusion's learning-rate warm-up
  shrinks with its run.

It resumes: each stage leaves its output under --output_dir and is skipped when that is there, so the same command
goes on where it stopped. What the table is made of lives in the repo too (--record, docs/metaworld_mt10.json):
each row's training (steps, flags, checkpoint digest) and each task's successes, episode by episode, and seconds,
written as each finishes. On a machine without --output_dir a row is trained again for its recorded steps, its
checkpoint must match the recorded digest (lerobot-train is deterministic on a CPU for a seed and a step count),
and only the tasks missing from the record are evaluated. table.md holds every task evaluated so far.
"""

import argparse
import hashlib
import json
import re
import shutil
import time
from datetime import datetime
from pathlib import Path

from lerobot_policy_jepawam.cli.common import BIN, run_cli
from lerobot_policy_jepawam.cli.evaluation import lerobot_eval
from lerobot_policy_jepawam.cli.quickstart import (
    BENCHMARKS,
    EVAL_SEED,
    QuickstartConfig,
    QuickstartEnv,
    dataset_flags,
    eval_env_flags,
    jepa_wam_flags,
    record_demos,
    write_backbones,
)
from lerobot_policy_jepawam.cli.significance import mcnemar, wilson
from lerobot_policy_jepawam.data.files import write_atomically
from lerobot_policy_jepawam.policies.jepa_wam.precision import describe_cpu
from lerobot_policy_jepawam.sim.config import split_tasks
from lerobot_policy_jepawam.sim.demos import video_backend

BENCH = BENCHMARKS["metaworld"]
# Rollouts per MT10 task (MetaWorld's order) holding the experts' first 50 successes at seed 1: door-open's expert
# fails 2 of its first 52 seeds and peg-insert-side's 9 of 59; the others solve every one.
ROLLOUTS = "50,50,50,52,50,50,50,59,50,50"
EPISODES = 50
# A row's step time is measured on steps 40-100 of a first run: before them, data and caches are still coming in
# from disk (jepa_wam's first 40 steps take a third longer than its later ones).
CALIBRATION_STEPS, CALIBRATION_LOG_FREQ, CALIBRATION_SKIP = 100, 10, 4
PEER_FLAGS = ("--policy.device=cpu", "--policy.push_to_hub=false", "--policy.pretrained_backbone_weights=null")
ROWS = ("jepa_wam", "act", "jepa_wam_lambda0", "diffusion")
RECORD = Path(__file__).parents[1] / "docs" / "metaworld_mt10.json"
CHECKPOINT = "train/checkpoints/last/pretrained_model"
# lerobot-eval seeds episode i with seed + i whatever the batch, so the batch changes no episode (ACT's reach-v3 at
# batch 1 repeats its first ten episodes at batch 10, rewards to 0.01). It changes the time: ten async envs on two
# cores thrash, and a failing ACT episode takes 45 s at batch 10 against 13-23 s alone. jepa_wam's rows run at 10,
# the fastest for its policy on 2 cores (benchmarks/eval_throughput.py; the λ_wm = 0 row's record ran at 1).
# Diffusion's sampler is compute-bound (10 passes of a 263M-parameter U-Net for each 32-step chunk: 3.5 s at batch 1,
# 10 s at batch 10), so it runs ten envs in one process, stepped in turn: about 30 s an episode, not 80.
EVAL_BATCH = {row: ("--eval.batch_size=1", "--eval.use_async_envs=false") for row in ROWS} | {
    "jepa_wam": ("--eval.batch_size=10", "--eval.use_async_envs=true"),
    "jepa_wam_lambda0": ("--eval.batch_size=10", "--eval.use_async_envs=true"),
    "diffusion": ("--eval.batch_size=10", "--eval.use_async_envs=false")}


def row_train_flags(row: str, root: Path) -> list[str]:
    """lerobot-train's flags for a row but --steps and the run's own: policy, dataset and batch."""
    if row.startswith("jepa_wam"):
        more = [*BENCH.policy_flags, f"--policy.feature_cache={root / 'features'}"]
        if row == "jepa_wam_lambda0":
            more.append("--policy.transition_loss_weight=0")
        return [*jepa_wam_flags(root / "backbones", more), *dataset_flags(BENCH.repo_id, root / "data"),
                "--batch_size=32", "--num_workers=1"]
    peer = {"act": [], "diffusion": ["--policy.use_group_norm=true", "--policy.noise_scheduler_type=DDIM",
                                     "--policy.num_inference_steps=10"]}[row]
    return [f"--policy.type={row}", *PEER_FLAGS, *peer, *dataset_flags("local/metaworld_peers", root / "peers_data")]


def seconds_per_step(log: str, log_freq: int, skip: int) -> float:
    """The mean time of a step from a lerobot-train log's record `skip` to its last: read off the log, since
    jepa_wam's loss record (`--policy.loss_log`) holds no times and LeRobot's act and diffusion write none."""
    stamps = [datetime.strptime(m[1], "%Y-%m-%d %H:%M:%S")
              for m in re.finditer(r"INFO (\d{4}-\d\d-\d\d [\d:]+) \S+ step:\S+ .*? loss:", log)]
    if len(stamps) < skip + 2:
        raise ValueError(f"fewer than {skip + 2} training records in the calibration log")
    return (stamps[-1] - stamps[skip - 1]).total_seconds() / ((len(stamps) - skip) * log_freq)


def done(path: Path, make) -> dict:
    """`path`'s record, written by `make()` the first time."""
    if not path.is_file():
        path.write_text(json.dumps(make(), indent=2))
    return json.loads(path.read_text())


def timed(cmd: list[str], log: Path) -> dict:
    start = time.time()
    run_cli(cmd, log)
    return {"minutes": round((time.time() - start) / 60, 1)}


def peers_dataset(root: Path) -> dict:
    """The demonstrations less the raw observation, with LeRobot's own dataset tool (`lerobot-edit-dataset`)."""
    from lerobot.datasets.dataset_tools import remove_feature
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    demos = LeRobotDataset(BENCH.repo_id, root=root / "data", video_backend=video_backend())
    peers = remove_feature(demos, "observation.environment_state", output_dir=root / "peers_data",
                           repo_id="local/metaworld_peers")
    return {"features": list(peers.meta.features)}


def prepare(cfg: QuickstartConfig, root: Path) -> None:
    """The stand-in backbones, the demonstrations, the peers' copy of them and jepa_wam's feature cache."""
    prepare_demos(cfg, root)
    done(root / "peers_data.json", lambda: peers_dataset(root))
    cache_features(root)


def prepare_demos(cfg: QuickstartConfig, root: Path) -> None:
    """The stand-in backbones and the demonstrations."""
    done(root / "backbones.json", lambda: write_backbones(root / "backbones", cfg))
    done(root / "demos.json", lambda: {"expert_success": record_demos(cfg, root / "data")})


def cache_features(root: Path) -> dict:
    """jepa_wam's feature cache of `root`'s demonstrations with `root`'s backbones (once)."""
    return done(root / "features.json", lambda: timed([
        str(BIN / "jepawam-cache"), *jepa_wam_flags(root / "backbones", list(BENCH.policy_flags)),
        *dataset_flags(BENCH.repo_id, root / "data"), f"--cache_dir={root / 'features'}", "--batch_size=64",
        "--num_workers=1"], root / "features.log"))


def train(row: str, root: Path, budget_s: float, steps: int | None = None, seed: int = 1) -> dict:
    """Calibrate, then train the row for the budget, or for `steps` without calibrating; -> its steps, time per step
    (None uncalibrated), wall minutes, flags and checkpoint digest."""
    out, flags = root / row, row_train_flags(row, root)
    out.mkdir(exist_ok=True)
    lerobot_train = [str(BIN / "lerobot-train"), f"--seed={seed}", "--wandb.enable=false"]
    step_s = None
    if steps is None:
        shutil.rmtree(out / "calibration", ignore_errors=True)
        log = run_cli([*lerobot_train, *flags, f"--steps={CALIBRATION_STEPS}", f"--log_freq={CALIBRATION_LOG_FREQ}",
                       f"--save_freq={CALIBRATION_STEPS}", f"--output_dir={out / 'calibration'}"],
                      out / "calibration.log")
        step_s = seconds_per_step(log, CALIBRATION_LOG_FREQ, CALIBRATION_SKIP)
        steps = max(CALIBRATION_STEPS, int(budget_s / step_s) // 10 * 10)
    if row == "diffusion":
        from lerobot.configs.train import TrainPipelineConfig
        from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

        # Its warm-up (500 steps) is sized for LeRobot's default run (100,000 steps) and would outlast this one; it
        # shrinks with the run, as LeRobot's cosine-decay schedule scales its own for a shorter run.
        warmup = round(DiffusionConfig.scheduler_warmup_steps * steps / TrainPipelineConfig.steps)
        flags.append(f"--policy.scheduler_warmup_steps={max(1, warmup)}")
    shutil.rmtree(out / "train", ignore_errors=True)
    start = time.time()
    run_cli([*lerobot_train, *flags, f"--steps={steps}", "--log_freq=25", f"--save_freq={steps}",
             f"--output_dir={out / 'train'}"], out / "train.log")
    return {"steps": steps, "calibrated_s_per_step": step_s and round(step_s, 3),
            "train_minutes": round((time.time() - start) / 60, 1), "flags": flags,
            "checkpoint": digest(out / CHECKPOINT)}


def digest(checkpoint: Path) -> str:
    """The sha256 of a checkpoint's weights."""
    return hashlib.sha256((checkpoint / "model.safetensors").read_bytes()).hexdigest()


def trained(row: str, root: Path, budget_s: float, record: dict, steps: int | None = None, seed: int = 1) -> dict:
    """The row's training record: kept under --output_dir, else in the record, where a checkpoint trained again for
    its recorded steps must be the recorded one before the row's recorded episodes may stand beside new ones. A row
    neither has trains for `steps`, or for the budget when None."""
    recorded = record.get(row, {}).get("train")
    if recorded:
        if steps not in (None, recorded["steps"]):
            raise SystemExit(f"--steps: {row} is recorded at {recorded['steps']} steps, not {steps}; remove "
                             f"\"{row}\" from the record to run the row anew")
        steps = recorded["steps"]
        if not (root / row / CHECKPOINT / "model.safetensors").is_file():
            (root / row / "train.json").unlink(missing_ok=True)
    got = done(root / row / "train.json", lambda: train(row, root, budget_s, steps, seed))
    if recorded and got["checkpoint"] != recorded["checkpoint"]:
        raise SystemExit(f"{row}: its checkpoint ({got['checkpoint'][:12]}) is not the one its recorded episodes "
                         f"came from ({recorded['checkpoint'][:12]}). Training repeats its weights bit for bit on a "
                         f"CPU of the kind that recorded them (one with AVX-512 BF16); this one: {describe_cpu()}. "
                         f"Remove \"{row}\" from the record to run the row anew")
    return recorded or got


def evaluate(row: str, task: str, root: Path) -> dict:
    """lerobot-eval of the row's checkpoint on one task -> its successes, episode by episode, and its seconds."""
    deploy = ["--policy.deploy_only=true"] if row.startswith("jepa_wam") else []
    env = [f for f in eval_env_flags(BENCH, task) if not f.startswith("--eval.use_async_envs")]
    return evaluated(root / row / CHECKPOINT, task, [*deploy, *env, f"--eval.n_episodes={EPISODES}",
                                                     *EVAL_BATCH[row], f"--seed={EVAL_SEED}",
                                                     f"--job_name={row}_{task}"], root / row / "eval" / task)


def evaluated(checkpoint: Path, task: str, flags: list[str], out: Path) -> dict:
    """lerobot-eval of `checkpoint` on `task` with `flags` into `out`, unless `out` holds its eval_info.json already
    -> what the records keep of a task: its successes, episode by episode, and its seconds."""
    got = lerobot_eval(checkpoint, flags, out, resume=True)
    return {"successes": got.successes[task], "eval_s": round(got.seconds)}


def read_record(path: Path) -> dict:
    return json.loads(path.read_text()) if path.is_file() else {}


def write_record(path: Path, record: dict) -> None:
    write_atomically(path, lambda tmp: tmp.write_text(json.dumps(record, indent=1) + "\n"))


def cell(successes: int, n: int) -> str:
    low, high = wilson(successes, n)
    return f"{successes} / {n}, {100 * successes / n:.0f} % [{100 * low:.0f}–{100 * high:.0f}]"


def paired(episodes: dict, rows: list[str], tasks: list[str]) -> list[str]:
    """Markdown: each row against the first, episode by episode over the tasks both have evaluated. lerobot-eval
    seeds episode i alike for every row, so the rows meet the same 50 scenes a task and a paired test applies."""
    if len(rows) < 2:
        return []
    lines = ["", f"| against {rows[0]}, same episodes | tasks | solved by {rows[0]} only | by the row only "
                 "| exact McNemar p |", "|---|---|---|---|---|"]
    for row in rows[1:]:
        common = [t for t in tasks if (rows[0], t) in episodes and (row, t) in episodes]
        if common:
            only_first, only_row, p = mcnemar([s for t in common for s in episodes[rows[0], t]],
                                              [s for t in common for s in episodes[row, t]])
            lines.append(f"| {row} | {len(common)} | {only_first} | {only_row} | {p:.2g} |")
    return lines


def table(record: dict, rows: list[str], tasks: list[str]) -> str:
    """Markdown: per task, per LeRobot difficulty group and over MT10, each row's successes with Wilson 95 %
    intervals, each row against the first on the same episodes, then each row's training."""
    from lerobot.envs.metaworld import DIFFICULTY_TO_TASKS

    group = {task: name for name, members in DIFFICULTY_TO_TASKS.items() for task in members}
    episodes = {(row, task): got["successes"] for row in rows for task in tasks
                if (got := record.get(row, {}).get("tasks", {}).get(task))}
    lines = ["| task (LeRobot's group) | " + " | ".join(rows) + " |", "|---" * (len(rows) + 1) + "|"]
    pools = {f"{task} ({group.get(task, '?')})": [task] for task in tasks}
    pools |= {f"**{name}**": [t for t in tasks if group.get(t) == name] for name in DIFFICULTY_TO_TASKS}
    pools["**all tasks**"] = tasks
    for label, members in pools.items():
        if not members:
            continue
        cells = []
        for row in rows:
            got = [episodes[row, t] for t in members if (row, t) in episodes]
            done_all = len(got) == len(members)
            cells.append(cell(sum(map(sum, got)), sum(map(len, got))) if done_all else "not yet")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines += paired(episodes, rows, tasks)
    lines += ["", "| row | steps | batch | training wall time | s / step (calibration) |", "|---|---|---|---|---|"]
    for row in rows:
        if r := record.get(row, {}).get("train"):
            batch = next((f.split("=")[1] for f in r["flags"] if f.startswith("--batch_size=")), "8")
            lines.append(f"| {row} | {r['steps']} | {batch} | {r['train_minutes']} min "
                         f"| {r['calibrated_s_per_step'] or 'not calibrated'} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--output_dir", type=Path, default=Path("outputs/mt10"))
    parser.add_argument("--rows", default=",".join(ROWS), help=f"a comma list of {ROWS}, trained in that order")
    parser.add_argument("--budget_min", type=float, default=45.0, help="each row's training wall time")
    parser.add_argument("--record", type=Path, default=RECORD, help="each row's training and episodes, kept in git")
    parser.add_argument("--steps", default="", help="ROW=N,...: train these rows for N steps instead of calibrating, "
                        "to repeat a row of the table on a machine of another speed")
    args = parser.parse_args()
    rows = [r.strip() for r in args.rows.split(",") if r.strip()]
    if bad := sorted(set(rows) - set(ROWS)):
        parser.error(f"--rows: unknown {bad}; choose from {ROWS}")
    try:
        steps = {row.strip(): int(n) for row, n in (pair.split("=") for pair in args.steps.split(",") if pair)}
    except ValueError:
        parser.error(f"--steps: {args.steps!r} must read ROW=N,... (e.g. --steps=diffusion=430)")
    if bad := sorted(set(steps) - set(rows)):
        parser.error(f"--steps: {bad} not in --rows {rows}")
    print(run(args.output_dir, rows, args.budget_min * 60, args.record, steps))


def demos_config(root: Path, tasks: str = "mt10", rollouts: str = ROLLOUTS) -> QuickstartConfig:
    """The quickstart's MetaWorld set-up for the MT10 demonstrations and the random stand-in backbones."""
    return QuickstartConfig(output_dir=root, env=QuickstartEnv(type="metaworld"), tasks=tasks, num_episodes=rollouts,
                            encoder="random")


def run(root: Path, rows: list[str], budget_s: float, record_path: Path, steps: dict[str, int] | None = None,
        tasks: str = "mt10", rollouts: str = ROLLOUTS) -> str:
    """Every stage not yet done -> the table."""
    root.mkdir(parents=True, exist_ok=True)
    record = read_record(record_path)
    cfg = demos_config(root, tasks, rollouts)
    prepare(cfg, root)
    for row in rows:
        entry = record.setdefault(row, {"train": None, "tasks": {}})
        entry["train"] = trained(row, root, budget_s, record, (steps or {}).get(row))
        write_record(record_path, record)
        for task in split_tasks(cfg.tasks):
            if task not in entry["tasks"]:
                entry["tasks"][task] = evaluate(row, task, root)
                write_record(record_path, record)
            (root / "table.md").write_text(table(record, rows, split_tasks(cfg.tasks)))
    return (root / "table.md").read_text()


if __name__ == "__main__":
    main()
