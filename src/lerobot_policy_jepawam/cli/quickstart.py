"""`jepawam-quickstart`: the project's main job on a bare CPU machine, with LeRobot's own CLIs.

    scripted demos (jepawam-demos) -> V-JEPA features (jepawam-cache) -> lerobot-train --policy.type=jepa_wam
    -> lerobot-eval

on the embedded Fetch language tasks (`--env.type=jepawam_fetch`, the default) or on LeRobot's MetaWorld
(`--env.type=metaworld`: its env and experts, rendered as `--env.type=jepawam_metaworld` renders by default, 128 px
without shadows), and the same evaluation of the same policy before training, on the same seeds. No hub, no GPU:
the backbones are tiny stand-ins in the official formats, a V-JEPA (on Fetch pretrained on its frames and shipped,
on MetaWorld random) and a random Qwen (`lerobot_policy_jepawam.testing.tiny`), V-JEPA frozen, Qwen trained fully
(`--policy.preset=tiny`).

Writes to --output_dir: results.json (per-task success, trained vs untrained), training_loss.png (action
and transition losses, from the policy's record of every step, train/losses.jsonl), rollout_<task>.mp4, and the
logs, datasets and checkpoints behind them.
"""

import json
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

from lerobot_policy_jepawam.cli.common import BIN, fail, parse, run_cli, saved_figure
from lerobot_policy_jepawam.cli.evaluation import lerobot_eval
from lerobot_policy_jepawam.flags import switch
from lerobot_policy_jepawam.sim.config import split_tasks
from lerobot_policy_jepawam.sim.demos import episodes_per_task, record, record_metaworld, video_backend
from lerobot_policy_jepawam.sim.tasks import TASK_NAMES, TASKS

EVAL_SEED = 1000
LOSS_LOG = "losses.jsonl"  # the policy's `loss_log`, in lerobot-train's --output_dir
QWEN_DIR, VJEPA_FILE = "qwen", "vjepa2_1_tiny.pt"  # under <output_dir>/backbones
# The stand-in V-JEPA pretrained by `jepawam-pretrain-encoder` on the Fetch tasks' frames (docs/results.md says how).
PRETRAINED_ENCODER = Path(__file__).parents[1] / "assets" / "vjepa2_1_fetch_96.pt"
EnvType = Literal["jepawam_fetch", "metaworld"]


@dataclass(frozen=True)
class Benchmark:
    """What the quickstart does differently on each benchmark."""

    name: str  # in the loss plot's title
    repo_id: str
    demos_per_task: dict[str, int]  # the default tasks and their demonstrations
    env_type: str  # lerobot-eval's --env.type
    image_size: int  # of the demos' frames and lerobot-eval's
    eval_env_flags: tuple[str, ...]  # lerobot-eval's others, beside --env.task
    policy_flags: tuple[str, ...]  # ahead of the command line's own --policy.* flags, which may override them
    encoder: Literal["pretrained", "random"]  # the default --encoder


BENCHMARKS = {
    # Training samples frames: a reach is ~3 steps and a push ~20, so reach needs many more demonstrations.
    "jepawam_fetch": Benchmark("the Fetch tasks", "local/jepawam_fetch",
                               {"reach": 1200, "push": 100, "pick_place": 100},
                               "jepawam_fetch", 96, ("--eval.use_async_envs=false",), (), "pretrained"),
    # One easy, one medium and one hard task by LeRobot's grouping, 50 demonstrations each as its hub dataset has.
    # At 80 fps a chunk of 16 is 0.2 s, re-planned every 8 steps; δ = 32 steps is 0.4 s, about half an expert's
    # episode here (45-90 steps), where the MetaWorld preset's 1.55 s would outlast every one.
    "metaworld": Benchmark("MetaWorld", "local/jepawam_metaworld", {"button-press-topdown-v3": 50, "sweep-into-v3": 50,
                                                                    "push-v3": 50},
                           "jepawam_metaworld", 128, ("--env.shadow_size=0", "--eval.use_async_envs=true"),
                           ("--policy.camera_keys=[observation.image]", "--policy.chunk_size=16",
                            "--policy.n_action_steps=8", "--policy.future_offset=32"), "random"),
}


@dataclass
class QuickstartEnv:
    """The benchmark: `jepawam_fetch`, the embedded Fetch tasks, or `metaworld`, LeRobot's MetaWorld env and
    experts, rendered at 128 px without shadows (`--env.type=jepawam_metaworld`'s default) for a CPU."""

    type: EnvType = "jepawam_fetch"


@dataclass
class QuickstartConfig:
    """Scripted demos -> V-JEPA features -> lerobot-train -> lerobot-eval of the trained and the untrained policy on
    the embedded Fetch tasks or on MetaWorld, on the CPU. Any other `--policy.<field>=<value>` goes to jepawam-cache and
    lerobot-train (e.g. an ablation row's: --policy.transition_loss_weight=0 is the paper's "V-JEPA only")."""

    output_dir: Path = Path("outputs/quickstart")  # results.json, training_loss.png, rollouts, logs, data
    overwrite: bool = switch()  # replace an existing --output_dir
    smoke: bool = switch()  # 2 demos per task, 3 steps, 2 eval episodes (CI); flags given with it still apply
    env: QuickstartEnv = field(default_factory=QuickstartEnv)
    # A comma list; empty: reach,push,pick_place on Fetch, button-press-topdown-v3,sweep-into-v3,push-v3 on MetaWorld
    tasks: str = ""
    # Demos: one count, or one per task; empty: 1200 reach, 100 push, 100 pick_place on Fetch, 50 a task on MetaWorld
    num_episodes: str = ""
    steps: int = 1500  # lerobot-train's
    batch_size: int = 32  # lerobot-train's
    eval_episodes: int = 20  # per task, for each policy
    seed: int = 1  # of the demos, a random encoder and training
    # The stand-in V-JEPA (vit_tiny_96): `pretrained` (shipped, pretrained on the Fetch tasks' frames), `random`, or
    # a file from jepawam-pretrain-encoder; `default` is pretrained on Fetch, random on MetaWorld (docs say why).
    encoder: str = "default"

    def __post_init__(self):
        self.tasks = self.tasks or ",".join(self.benchmark.demos_per_task)
        if self.encoder == "default":
            self.encoder = self.benchmark.encoder
        elif self.encoder not in ("pretrained", "random") and not Path(self.encoder).is_file():
            raise ValueError(f"--encoder={self.encoder}: neither `pretrained`, `random` nor a file")
        if self.on_metaworld:
            from importlib.util import find_spec

            from lerobot_policy_jepawam.sim.metaworld import metaworld_tasks

            if find_spec("metaworld") is None:
                raise ValueError("--env.type=metaworld needs MetaWorld: pip install lerobot_policy_jepawam[metaworld]")

            try:  # groups spelt out, so each task is demonstrated, evaluated and reported alone
                self.tasks = ",".join(metaworld_tasks(self.tasks))
            except ValueError as err:
                raise ValueError(str(err).replace("`env.task`", "--tasks")) from None
        elif unknown := sorted(set(split_tasks(self.tasks)) - set(TASK_NAMES)):
            raise ValueError(f"unknown --tasks {unknown}; choose from {TASK_NAMES}")
        demos_per_task(self)  # a bad --num_episodes says so

    @property
    def on_metaworld(self) -> bool:
        return self.env.type == "metaworld"

    @property
    def benchmark(self) -> Benchmark:
        return BENCHMARKS[self.env.type]


# `--smoke` is these flags, ahead of the command line's.
SMOKE = ["--num_episodes=2", "--steps=3", "--batch_size=4", "--eval_episodes=2"]


# The policy flags the quickstart sets itself; any other `--policy.<field>` passes through.
OWN_FLAGS = ("type", "preset", "qwen_model", "vjepa_checkpoint", "device", "push_to_hub", "feature_cache",
             "loss_log")


def jepa_wam_flags(backbones: Path, more: list[str]) -> list[str]:
    return ["--policy.type=jepa_wam", "--policy.preset=tiny", f"--policy.qwen_model={backbones / QWEN_DIR}",
            f"--policy.vjepa_checkpoint={backbones / VJEPA_FILE}", "--policy.device=cpu",
            "--policy.push_to_hub=false", *more]


def dataset_flags(repo_id: str, data: Path) -> list[str]:
    """The CLIs' flags reading the local dataset at `data`, with the decoder LeRobot would settle on."""
    return [f"--dataset.repo_id={repo_id}", f"--dataset.root={data}", f"--dataset.video_backend={video_backend()}"]


def eval_env_flags(bench: Benchmark, tasks: str) -> list[str]:
    """lerobot-eval's env flags for `tasks` on `bench`, as results.json records them."""
    return [f"--env.type={bench.env_type}", f"--env.image_size={bench.image_size}", *bench.eval_env_flags,
            f"--env.task={tasks}"]


def check_policy_flags(flags: list[str]) -> str | None:
    """Why these pass-through flags cannot configure a jepa_wam policy, or None: checked before the demos run."""
    import dataclasses

    import draccus

    from lerobot_policy_jepawam.policies.jepa_wam.configuration_jepawam import JepaWamConfig

    fields = {field.name for field in dataclasses.fields(JepaWamConfig)}
    for flag in flags:
        name = flag.removeprefix("--policy.").split("=", 1)[0].split(".", 1)[0]
        if not flag.startswith("--policy.") or "=" not in flag:
            return f"unrecognised argument {flag!r}; the quickstart passes on only --policy.<field>=<value>"
        if name in OWN_FLAGS:
            return f"--policy.{name} is set by the quickstart itself"
        if name not in fields:
            return f"--policy.{name}: jepa_wam has no such field"
    try:
        # With the device the CLIs get: without it LeRobot warns that it picked the CPU.
        draccus.parse(JepaWamConfig, args=["--preset=tiny", "--device=cpu",
                                           *("--" + f.removeprefix("--policy.") for f in flags)])
    except draccus.utils.ParsingError as err:  # the value's own message is the cause draccus wraps
        return f"{' '.join(flags)}: {err.__cause__ or err}"
    return None


def _write_encoder(path: Path, cfg: QuickstartConfig) -> dict:
    """The stand-in V-JEPA file, and what results.json records of it (its weights' fingerprint, as the cache's)."""
    from lerobot_policy_jepawam.data.feature_cache import encoder_fingerprint
    from lerobot_policy_jepawam.models.vjepa import build_encoder, load_pretrained
    from lerobot_policy_jepawam.testing.tiny import write_tiny_vjepa

    if cfg.encoder == "random":
        write_tiny_vjepa(path, preset="vit_tiny_96", seed=cfg.seed)
    else:
        path.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(PRETRAINED_ENCODER if cfg.encoder == "pretrained" else cfg.encoder, path)
    encoder = build_encoder("vit_tiny_96")
    try:
        load_pretrained(encoder, str(path))
    except ValueError:
        fail(f"--encoder={cfg.encoder} does not load into the quickstart's stand-in; write it with "
             "jepawam-pretrain-encoder --vjepa_preset=vit_tiny_96")
    return {"source": cfg.encoder, "sha256": encoder_fingerprint(encoder)}


def _write_untrained(out: Path, trained: Path, repo_id: str, data: Path, seed: int) -> Path:
    """The policy lerobot-train started from (the config it saved, the same seed), saved as a checkpoint."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy, make_pre_post_processors
    from lerobot.utils.random_utils import set_seed

    cfg = PreTrainedConfig.from_pretrained(trained)
    meta = LeRobotDatasetMetadata(repo_id, root=data)
    set_seed(seed)
    policy = make_policy(cfg, ds_meta=meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    for part in (policy, pre, post):
        part.save_pretrained(out)
    return out


def _evaluate(name: str, checkpoint: Path, cfg: QuickstartConfig) -> dict[str, float]:
    got = lerobot_eval(checkpoint, ["--policy.deploy_only=true", *eval_env_flags(cfg.benchmark, cfg.tasks),
                                    f"--eval.n_episodes={cfg.eval_episodes}",
                                    f"--eval.batch_size={min(cfg.eval_episodes, 10)}", f"--seed={EVAL_SEED}",
                                    f"--job_name=quickstart_{name}"], cfg.output_dir / f"eval_{name}")
    return {task: got.pc_success[task] for task in split_tasks(cfg.tasks)}


def recorded_losses(record: Path, window: int = 1) -> tuple[list[int], dict[str, list[float]]]:
    """A `--policy.loss_log` record's loss terms (jepa_wam's `loss`, `action_loss`, `transition_loss`), each the
    mean of `window` steps placed at the last, as lerobot-train's `--log_freq=window` logs them -> the steps and each
    term's values. A step recorded twice (by a resumed run) counts by its last line."""
    by_step = {}
    for line in record.read_text().splitlines():
        entry = json.loads(line)
        by_step[entry.pop("step")] = entry
    names = [name for name, value in next(iter(by_step.values()), {}).items() if isinstance(value, int | float)]
    windows: dict[int, list[dict]] = {}
    for step in sorted(by_step):
        windows.setdefault((step - 1) // window + 1, []).append(by_step[step])
    ends = [n for n, entries in windows.items() if len(entries) == window]  # lerobot-train logs no part window
    return [n * window for n in ends], {name: [sum(e[name] for e in windows[n]) / window for n in ends]
                                        for name in names}


def _plot_losses(record: Path, log_freq: int, path: Path, benchmark: str) -> None:
    steps, terms = recorded_losses(record, log_freq)
    if not steps:
        return
    with saved_figure(path, figsize=(6, 3.5)) as (_, ax):
        ax.plot(steps, terms["action_loss"], label="action loss (flow matching)")
        ax.plot(steps, terms["transition_loss"], label="transition loss (patch cosine)")
        ax.set_xlabel("optimizer step")
        ax.set_ylabel("loss")
        ax.set_title(f"JEPA-WAM tiny on {benchmark}")
        ax.legend()


def demos_per_task(cfg: QuickstartConfig) -> dict[str, int]:
    tasks = split_tasks(cfg.tasks)
    default = cfg.benchmark.demos_per_task
    return episodes_per_task(tasks, cfg.num_episodes or ",".join(str(default.get(t, 50)) for t in tasks))


def write_backbones(backbones: Path, cfg: QuickstartConfig) -> dict:
    """The stand-in Qwen, its vocabulary the benchmark's instructions, and V-JEPA -> what results.json records of
    the encoder."""
    from transformers.utils import logging as transformers_logging

    from lerobot_policy_jepawam.testing.tiny import write_tiny_qwen

    transformers_logging.disable_progress_bar()  # writing and loading the stand-in Qwen: a bar per file
    if cfg.on_metaworld:
        from lerobot.envs.metaworld import TASK_DESCRIPTIONS

        corpus = list(TASK_DESCRIPTIONS.values())
    else:
        corpus = [task.instruction for task in TASKS.values()]
    write_tiny_qwen(backbones / QWEN_DIR, corpus=corpus, hidden_size=128, init_std=0.3)
    return _write_encoder(backbones / VJEPA_FILE, cfg)


def record_demos(cfg: QuickstartConfig, data: Path) -> dict[str, float]:
    """The benchmark's expert demonstrations as a LeRobotDataset at `data` -> {task: share of rollouts kept}."""
    bench, demos = cfg.benchmark, demos_per_task(cfg)
    if cfg.on_metaworld:
        from lerobot_policy_jepawam.sim.metaworld import JepaWamMetaworldEnvConfig

        env_cfg = JepaWamMetaworldEnvConfig(task=cfg.tasks, image_size=bench.image_size)
        return record_metaworld(env_cfg, demos, bench.repo_id, data, seed=cfg.seed)
    return record(demos, bench.repo_id, data, image_size=bench.image_size, video=False, seed=cfg.seed)


def log_freq(steps: int) -> int:
    return max(1, min(25, steps))


def cache_and_train(out: Path, backbones: Path, policy_flags: list[str], repo_id: str, data: Path, steps: int,
                    batch_size: int, seed: int) -> Path:
    """jepawam-cache, then lerobot-train on its features, of the dataset at `data` into `out` (features/, train/ and
    their logs) -> the policy's record of each step's losses."""
    # The frozen encoder runs once per frame here instead of twice per sample on every training step.
    features, train, dataset = out / "features", out / "train", dataset_flags(repo_id, data)
    run_cli([str(BIN / "jepawam-cache"), *jepa_wam_flags(backbones, policy_flags), *dataset,
             f"--cache_dir={features}", "--batch_size=64", "--num_workers=1"], out / "cache.log")
    run_cli([str(BIN / "lerobot-train"), *jepa_wam_flags(backbones, policy_flags), *dataset,
             f"--policy.feature_cache={features}", f"--policy.loss_log={train / LOSS_LOG}", f"--steps={steps}",
             f"--batch_size={batch_size}", f"--save_freq={steps}", f"--log_freq={log_freq(steps)}", "--num_workers=1",
             f"--seed={seed}", "--wandb.enable=false", f"--output_dir={train}"], out / "train.log")
    return train / LOSS_LOG


def run(cfg: QuickstartConfig, policy_flags: list[str]) -> dict:
    start, out, bench = time.time(), cfg.output_dir, cfg.benchmark
    backbones, data = out / "backbones", out / "data"
    encoder = write_backbones(backbones, cfg)
    policy_flags = [*bench.policy_flags, *policy_flags]
    expert = record_demos(cfg, data)

    losses = cache_and_train(out, backbones, policy_flags, bench.repo_id, data, cfg.steps, cfg.batch_size, cfg.seed)
    _plot_losses(losses, log_freq(cfg.steps), out / "training_loss.png", bench.name)
    trained = out / "train" / "checkpoints" / "last" / "pretrained_model"
    untrained = _write_untrained(out / "untrained" / "pretrained_model", trained, bench.repo_id, data, cfg.seed)

    results = {"untrained": _evaluate("untrained", untrained, cfg), "trained": _evaluate("trained", trained, cfg)}
    for task in split_tasks(cfg.tasks):
        videos = sorted((out / "eval_trained" / "videos").glob(f"{task}_*/*.mp4"))
        if videos:
            shutil.copy(videos[0], out / f"rollout_{task}.mp4")
    expert_key = "expert_success" if cfg.on_metaworld else "expert_success_with_dart_noise"
    summary = {"plan": asdict(cfg) | {"policy_flags": policy_flags}, "encoder": encoder,
               "demos_per_task": demos_per_task(cfg), expert_key: expert,
               "eval_env_flags": eval_env_flags(bench, cfg.tasks), "eval_seed": EVAL_SEED,
               "success_pc": results, "wall_minutes": round((time.time() - start) / 60, 1)}
    (out / "results.json").write_text(json.dumps(summary, indent=2, default=str))
    width = max(12, *(len(task) + 2 for task in split_tasks(cfg.tasks)))
    print(f"\n{'task':<{width}}{'untrained':>11}{'trained':>9}   ({cfg.eval_episodes} episodes each, seed {EVAL_SEED})")
    for task in split_tasks(cfg.tasks):
        print(f"{task:<{width}}{results['untrained'][task]:>10.0f}%{results['trained'][task]:>8.0f}%")
    print(f"wall time {summary['wall_minutes']} min; outputs in {out}")
    return summary


def config(args: list[str]) -> tuple[QuickstartConfig, list[str]]:
    """The command line's config and the `--policy.*` flags it passes on, all checked before any work."""
    policy_flags = [arg for arg in args if arg.startswith("--policy.")]
    if problem := check_policy_flags(policy_flags):
        fail(problem)
    own = [arg for arg in args if arg not in policy_flags]
    cfg = parse(QuickstartConfig, own)
    return (parse(QuickstartConfig, [*SMOKE, *own]) if cfg.smoke else cfg), policy_flags


def main() -> None:
    cfg, policy_flags = config(sys.argv[1:])
    if cfg.output_dir.exists() and any(cfg.output_dir.iterdir()):
        if not cfg.overwrite:
            fail(f"{cfg.output_dir} already holds a run; pass --overwrite or another --output_dir")
        shutil.rmtree(cfg.output_dir)
    cfg.output_dir.mkdir(parents=True, exist_ok=True)
    run(cfg, policy_flags)


if __name__ == "__main__":
    main()
