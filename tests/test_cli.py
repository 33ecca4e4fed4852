"""LeRobot's own CLIs, end to end, on a LeRobotDataset written here: plugin discovery after
`pip install`, `lerobot-train`, `--resume=true`, and `lerobot-eval --policy.path` on a checkpoint
directory that is all the eval machine has."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from helpers import (
    BIN,
    CAMERAS,
    SUPPORT,
    TASKS,
    _free_port,
    _policy_flags,
    _run,
    assert_global_quantiles,
    make_batch,
    saved_normaliser_stats,
    write_dataset,
)

from lerobot_policy_jepawam.cli import evaluation, quickstart
from lerobot_policy_jepawam.cli.quickstart import LOSS_LOG, PRETRAINED_ENCODER, recorded_losses
from lerobot_policy_jepawam.data.feature_cache import FeatureCache, encoder_fingerprint
from lerobot_policy_jepawam.models.vjepa import build_encoder, load_pretrained
from lerobot_policy_jepawam.testing.tiny import write_tiny_qwen, write_tiny_vjepa


def test_after_install_a_fresh_process_finds_the_policy_and_the_env_without_flags(tmp_path):
    """One interpreter, as a CLI starts: the plugin must not pay robosuite's import, yet once LeRobot's LIBERO env
    is imported it finds the repack's initial states (unadapted: FileNotFoundError on `<task>.pruned_init`)."""
    code = (
        "import importlib.metadata as md, json, sys\n"
        "facts = {'installed': 'lerobot_policy_jepawam' in {d.metadata['Name'] for d in md.distributions()}}\n"
        "from lerobot.utils.import_utils import register_third_party_plugins\n"
        "register_third_party_plugins()\n"
        "facts['sim_modules'] = sorted({'robosuite', 'lerobot.envs.libero'} & set(sys.modules))\n"
        "from lerobot.configs.policies import PreTrainedConfig\n"
        "from lerobot.policies.factory import get_policy_class\n"
        "facts['policies'] = sorted(PreTrainedConfig.get_known_choices())\n"
        "facts['jepa_wam_class'] = get_policy_class('jepa_wam').__name__\n"
        "from dataclasses import dataclass\n"
        "import draccus\n"
        "from lerobot.envs.configs import EnvConfig\n"
        "@dataclass\n"
        "class Eval:\n"
        "    env: EnvConfig\n"
        "cfg = draccus.parse(Eval, args=['--env.type=jepawam_fetch', '--env.task=push', '--env.image_size=96']).env\n"
        "facts['env'] = [type(cfg).__name__, list(cfg.features['pixels/front'].shape)]\n"
        "import lerobot.envs.libero as libero\n"
        "init = libero.get_task_init_states\n"
        "facts['libero_init_states'] = f'{init.__module__}.{init.__qualname__}'\n"
        "open('facts.json', 'w').write(json.dumps(facts))\n"
    )
    _run([sys.executable, "-c", code], tmp_path)
    facts = json.loads((tmp_path / "facts.json").read_text())
    assert facts["installed"]
    assert facts["sim_modules"] == []
    assert {"jepa_wam", "pi05_jepa"} <= set(facts["policies"]) and facts["jepa_wam_class"] == "JepaWamPolicy"
    assert facts["env"] == ["JepaWamFetchEnvConfig", [96, 96, 3]]
    assert facts["libero_init_states"] == "lerobot_policy_jepawam.compat.libero_offline._suite_init_states"


def test_dataset_delivers_t_and_t_plus_delta_clamped_at_episode_end(tmp_path, make_config):
    """The target's future frame comes from LeRobot's delta timestamps; past the end it is the last frame."""
    import torch
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    root = write_dataset(tmp_path / "data", episodes=1, length=12)
    meta = LeRobotDatasetMetadata("local/jepawam_toy", root=root)
    config = make_config()  # δ = 3
    ds = LeRobotDataset("local/jepawam_toy", root=root, delta_timestamps=resolve_delta_timestamps(config, meta))
    plain = LeRobotDataset("local/jepawam_toy", root=root)
    cam = CAMERAS[0]
    for t, future in [(2, 5), (10, 11)]:
        item = ds[t]
        assert item[cam].shape == (2, 3, 48, 48)
        assert torch.equal(item[cam][0], plain[t][cam]) and torch.equal(item[cam][1], plain[future][cam])
        assert item[f"{cam}_is_pad"].tolist() == [False, t + 3 > 11]


def _recorded(record: Path) -> dict[int, list[dict]]:
    """step -> every line a `--policy.loss_log` record holds of it, in order."""
    lines = {}
    for line in record.read_text().splitlines():
        entry = json.loads(line)
        lines.setdefault(entry["step"], []).append(entry)
    return lines


def test_the_loss_record_is_written_where_set_by_rank_0_alone(make_config, tmp_path, monkeypatch):
    """`update`, which lerobot-train calls after each optimizer step, appends that step's losses: only on rank 0 of
    a multi-process run, and nowhere when `loss_log` is unset."""
    from lerobot_policy_jepawam.policies.jepa_wam.modeling_jepawam import JepaWamPolicy

    record = tmp_path / "run" / "losses.jsonl"
    policy = JepaWamPolicy(make_config(loss_log=str(record)))
    loss, logs = policy.forward(make_batch())
    policy.update()
    assert _recorded(record) == {1: [{"step": 1, "loss": loss.item(), **logs}]}
    with monkeypatch.context() as rank_1:
        rank_1.setattr(torch.distributed, "is_initialized", lambda: True)
        rank_1.setattr(torch.distributed, "get_rank", lambda: 1)
        policy.forward(make_batch())
        policy.update()
    assert list(_recorded(record)) == [1] and int(policy.train_step) == 2
    unset = JepaWamPolicy(make_config())
    (tmp_path / "cwd").mkdir()
    monkeypatch.chdir(tmp_path / "cwd")
    unset.forward(make_batch())
    unset.update()
    assert not any(Path().iterdir())


@pytest.mark.slow
def test_train_resume_exactly_and_eval_from_a_self_contained_checkpoint(tmp_path):
    """4 steps straight == the same run resumed (--resume=true) from its step-2 checkpoint: the same losses in the
    loss record, which the resumed run appends to, and the same parameters; resumed again, it runs on to 6. Then
    lerobot-eval on that checkpoint directory alone."""
    from safetensors.torch import load_file

    backbones = SimpleNamespace(qwen=write_tiny_qwen(tmp_path / "backbones" / "qwen", corpus=TASKS),
                                vjepa=write_tiny_vjepa(tmp_path / "backbones" / "vjepa.pt"))
    data = write_dataset(tmp_path / "data")
    out = tmp_path / "train"
    ckpts, record = out / "checkpoints", out / LOSS_LOG
    _run([str(BIN / "lerobot-train"), "--policy.type=jepa_wam", *_policy_flags(backbones),
          "--dataset.repo_id=local/jepawam_toy", f"--dataset.root={data}", "--batch_size=2", "--num_workers=0",
          "--log_freq=1", "--save_freq=2", "--wandb.enable=false", "--seed=3", "--steps=4",
          f"--policy.loss_log={record}", f"--output_dir={out}"], tmp_path)
    # Both losses are recorded, and the transition loss is live (future frames arrived through delta indices).
    straight = _recorded(record)
    assert sorted(straight) == [1, 2, 3, 4]
    assert all(line["action_loss"] > 0 and line["transition_loss"] > 0 for (line,) in straight.values())
    ckpt = ckpts / "000004" / "pretrained_model"
    assert (ckpt / "model.safetensors").is_file() and (ckpt / "qwen" / "tokenizer.json").is_file()
    # Normalised by the quantiles of all frames (not LeRobot's per-episode averages), then the state clamped.
    assert_global_quantiles(saved_normaliser_stats(ckpt), data)
    assert "jepa_wam_clamp_state" in (ckpt / "policy_preprocessor.json").read_text()

    straight_weights = load_file(ckpt / "model.safetensors")
    shutil.rmtree(ckpts / "000004")
    (ckpts / "last").unlink()
    (ckpts / "last").symlink_to("000002")
    _run([str(BIN / "lerobot-train"), "--resume=true",
          f"--config_path={ckpts / '000002' / 'pretrained_model' / 'train_config.json'}"], tmp_path)
    resumed = _recorded(record)  # the saved config holds `loss_log`: steps 3 and 4 again, after the first run's
    assert sorted(resumed) == [1, 2, 3, 4] and all(resumed[s] == straight[s] * 2 for s in (3, 4)), resumed
    assert json.loads((ckpts / "000004" / "training_state" / "training_step.json").read_text())["step"] == 4
    weights = load_file(ckpt / "model.safetensors")
    assert weights.keys() == straight_weights.keys() and all(torch.equal(weights[k], straight_weights[k])
                                                             for k in weights)
    # A resumed run can also go on past the steps it was started for.
    _run([str(BIN / "lerobot-train"), "--resume=true",
          f"--config_path={ckpts / 'last' / 'pretrained_model' / 'train_config.json'}", "--steps=6"], tmp_path)
    ckpt = ckpts / "000006" / "pretrained_model"
    assert json.loads((ckpts / "000006" / "training_state" / "training_step.json").read_text())["step"] == 6

    # The eval machine has only the checkpoint directory: no Qwen dir, no V-JEPA file, no dataset.
    deployed = tmp_path / "deployed"
    shutil.copytree(ckpt, deployed)
    shutil.rmtree(tmp_path / "backbones")
    shutil.rmtree(data)
    eval_dir = tmp_path / "eval"
    _run([str(BIN / "lerobot-eval"), f"--policy.path={deployed}", "--policy.device=cpu", "--policy.deploy_only=true",
          "--env.type=jepawam_toy", "--env.discover_packages_path=jepawam_toy_env",
          "--eval.n_episodes=2", "--eval.batch_size=2", f"--output_dir={eval_dir}"], tmp_path)
    info = json.loads((eval_dir / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 2


@pytest.mark.slow
def test_two_process_training_keeps_ranks_identical(tmp_path, backbones):
    """torchrun x2 (gloo, CPU) through lerobot-train: identical parameters on both ranks after every step,
    and the same logged keys on every rank and step (LeRobot all-reduces them). Ends within BOUND_S whatever
    happens: a rank that hangs dumps its stacks and exits, and the failure names it."""
    data = write_dataset(tmp_path / "data")
    probe = tmp_path / "probe"
    probe.mkdir()
    cmd = [str(BIN / "torchrun"), "--nproc_per_node=2", "--master_addr=127.0.0.1",
           f"--master_port={_free_port()}",
           str(SUPPORT / "train_with_rank_probe.py"),
           "--policy.type=jepa_wam", *_policy_flags(backbones), "--dataset.repo_id=local/jepawam_toy",
           f"--dataset.root={data}", "--batch_size=1", "--num_workers=0", "--log_freq=1", "--steps=3",
           f"--policy.loss_log={tmp_path / 'losses.jsonl'}", "--save_checkpoint=false", "--wandb.enable=false",
           f"--output_dir={tmp_path / 'out'}"]
    bound_s, rank_deadline_s = 240, 180  # a run takes ~15 s alone; the margin is for a loaded machine
    os.environ.update({"JEPAWAM_PROBE_DIR": str(probe), "JEPAWAM_RANK_DEADLINE_S": str(rank_deadline_s)})
    try:
        log = _run(cmd, tmp_path, timeout=bound_s, on_failure=lambda: _hung_ranks(probe))
    finally:
        os.environ.pop("JEPAWAM_PROBE_DIR")
        os.environ.pop("JEPAWAM_RANK_DEADLINE_S")
    assert "2 x 1 = 2" in log or "Effective batch size" in log
    ranks = [[json.loads(line) for line in (probe / f"rank{r}.jsonl").read_text().splitlines()] for r in (0, 1)]
    assert len(ranks[0]) == len(ranks[1]) == 3
    assert [s["params"] for s in ranks[0]] == [s["params"] for s in ranks[1]]
    assert all(s["logged"] == ["action_loss", "transition_loss"] for r in ranks for s in r)
    assert {step: len(lines) for step, lines in _recorded(tmp_path / "losses.jsonl").items()} == {1: 1, 2: 1, 3: 1}


def _hung_ranks(probe: Path) -> str:
    """The stacks of every rank that outlived its deadline (faulthandler wrote them before it exited)."""
    dumps = {path.stem: path.read_text() for path in sorted(probe.glob("rank*.stacks")) if path.stat().st_size}
    if not dumps:
        return "no rank reached its deadline"
    return "\n".join(f"--- {rank} hung; its threads:\n{stacks}" for rank, stacks in dumps.items())


@pytest.mark.slow
def test_quickstart_smoke_runs_end_to_end(tmp_path, monkeypatch):
    """With an ablation row's flag, which has to reach the cache (it holds that target), lerobot-train and the
    untrained twin alike."""
    out, row = tmp_path / "qs", "--policy.transition_target=future"
    log = _run([str(BIN / "jepawam-quickstart"), "--smoke", "--encoder=pretrained", row, f"--output_dir={out}"],
               tmp_path, timeout=900)
    results = json.loads((out / "results.json").read_text())
    assert set(results["success_pc"]["trained"]) == {"reach", "push", "pick_place"}
    assert results["plan"]["policy_flags"] == [row]
    # jepawam-cache wrote the frozen features and their targets, and lerobot-train's transition loss read them.
    assert "feature cache ready" in (out / "cache.log").read_text()
    assert FeatureCache(out / "features").meta["contents"] == ["current", "target"]
    steps, terms = recorded_losses(out / "train" / LOSS_LOG)
    assert steps == [1, 2, 3] and min(terms["transition_loss"]) > 0
    for checkpoint in (out / "train" / "checkpoints" / "last", out / "untrained"):
        saved = json.loads((checkpoint / "pretrained_model" / "config.json").read_text())
        assert saved["transition_target"] == "future"
    encoder = build_encoder("vit_tiny_96")
    load_pretrained(encoder, str(PRETRAINED_ENCODER))
    assert results["encoder"] == {"source": "pretrained", "sha256": encoder_fingerprint(encoder)}
    assert (out / "training_loss.png").stat().st_size > 0 and list(out.glob("rollout_*.mp4"))
    assert "untrained" in log
    for noise in ("Traceback", "OSError", "FutureWarning", "Adroit", "Map:", "Writing model shards",
                  "No accelerated backend", "is not available"):
        assert noise not in log, f"the quickstart's terminal shows {noise!r}"
    monkeypatch.setattr(sys, "argv", ["jepawam-quickstart", "--smoke", f"--output_dir={out}"])
    with pytest.raises(SystemExit, match="--overwrite"):  # an earlier run is never clobbered silently
        quickstart.main()
    assert (out / "results.json").is_file()


def test_quickstart_terminal_shows_progress_and_errors_not_library_noise(tmp_path):
    from lerobot_policy_jepawam.cli.common import _shown, run_cli

    step = "INFO 2026-12-15 21:14:42 ot_train.py:641 step:3 smpl:12 loss:2.503"
    assert _shown("Training:  10%|#  | 3/30 " + step + "\n") == step  # behind a progress bar
    assert _shown("INFO 2026-12-15 21:14:42 ot_train.py:300 Creating policy") is None
    assert _shown("ERROR 2026-12-15 21:14:42 ot_train.py:300 CUDA out of memory").startswith("ERROR")
    assert _shown("WARNING 2026-12-15 21:14:42 feature_cache.py:9 stale cache").startswith("WARNING")
    assert _shown("WARNING 2026-12-15 21:14:42 ice_utils.py:63 Using CPU, this will be slow.") is None
    assert _shown("OSError: libavutil.so.60: cannot open shared object file") is None
    assert _shown("  warnings.warn(") is None

    failing = [sys.executable, "-c", "import sys; print('last words'); sys.exit(3)"]
    with pytest.raises(SystemExit, match="(?s)command failed \\(3\\).*last words"):
        run_cli(failing, tmp_path / "failing.log")


def test_quickstart_refuses_policy_flags_it_cannot_pass_before_any_work():
    from lerobot_policy_jepawam.cli.quickstart import check_policy_flags

    assert check_policy_flags(["--policy.transition_loss_weight=0", "--policy.action_conditioning=full_hidden"]) is None
    refused = {"--steps=3": "--policy.<field>=<value>", "--policy.device=cuda": "set by the quickstart itself",
               "--policy.lambda_wm=0": "no such field", "--policy.transition_target=both": "must be one of",
               "--policy.chunk_size=x": "invalid literal"}
    for flag, reason in refused.items():
        assert reason in check_policy_flags([flag]), flag


def test_quickstart_demo_counts_follow_its_tasks():
    from lerobot_policy_jepawam.cli.quickstart import BENCHMARKS, QuickstartConfig, config, demos_per_task

    DEMOS_PER_TASK = BENCHMARKS["jepawam_fetch"].demos_per_task
    assert demos_per_task(QuickstartConfig()) == DEMOS_PER_TASK
    assert demos_per_task(QuickstartConfig(tasks="push")) == {"push": DEMOS_PER_TASK["push"]}
    assert demos_per_task(QuickstartConfig(tasks="reach,push", num_episodes="7")) == {"reach": 7, "push": 7}
    assert set(demos_per_task(config(["--smoke"])[0]).values()) == {2}


def test_quickstart_reads_flags_as_users_type_them_and_refuses_bad_ones_in_a_line():
    from lerobot_policy_jepawam.cli.quickstart import config

    cfg, policy_flags = config(["--smoke", "--steps=5", "--encoder=random", "--overwrite",
                                "--policy.transition_loss_weight=0", "--output_dir=elsewhere"])
    assert (cfg.smoke, cfg.steps, cfg.eval_episodes, cfg.encoder, cfg.overwrite) == (True, 5, 2, "random", True)
    assert cfg.output_dir == Path("elsewhere") and policy_flags == ["--policy.transition_loss_weight=0"]
    refused = {"--steps=x": "--steps: invalid literal", "--encoder=big": "--encoder=big: neither",
               "--tasks=fly": "unknown --tasks", "--num_episodes=1,2": "`num_episodes`",
               "--policy.device=cuda": "--policy.device is set", "--stepz=3": "unrecognized arguments: --stepz"}
    for flag, reason in refused.items():
        with pytest.raises(SystemExit) as exited:
            config([flag])
        assert reason in exited.value.code and "\n" not in exited.value.code, flag


def test_quickstart_encoder_may_be_a_pretrained_file_of_its_preset_and_nothing_else(tmp_path):
    from lerobot_policy_jepawam.cli.quickstart import _write_encoder, config

    mine, other = tmp_path / "mine.pt", tmp_path / "other.pt"
    write_tiny_vjepa(mine, preset="vit_tiny_96", seed=3)
    cfg, _ = config([f"--encoder={mine}"])
    written = tmp_path / "backbones" / "vjepa.pt"
    record = _write_encoder(written, cfg)
    assert record["source"] == str(mine) and written.read_bytes() == mine.read_bytes()
    encoder = build_encoder("vit_tiny_96")
    load_pretrained(encoder, str(mine))
    assert record["sha256"] == encoder_fingerprint(encoder)

    write_tiny_vjepa(other, preset="vit_tiny", seed=3)  # 16-px patches, not the quickstart's 8
    cfg, _ = config([f"--encoder={other}"])
    with pytest.raises(SystemExit) as exited:
        _write_encoder(tmp_path / "elsewhere" / "vjepa.pt", cfg)
    assert f"--encoder={other} does not load" in exited.value.code and "\n" not in exited.value.code


# The console scripts whose parsing is LeRobot's (cli/common.py), each with a field its `--help` must list.
SCRIPTS = {"jepawam-cache": "--cache_dir", "jepawam-fit-check": "--heldout_every",
           "jepawam-pretrain-encoder": "--mask_blocks", "jepawam-quickstart": "--eval_episodes",
           "jepawam-robustness": "--videos_per_cell", "jepawam-stats": "--dataset.repo_id",
           "jepawam-diagnose": "--gap_seconds"}


@pytest.mark.slow  # two interpreters importing LeRobot per script: ~30 s of CPU each
@pytest.mark.parametrize(("script", "field"), SCRIPTS.items())
def test_console_script_answers_help_and_a_bad_flag_without_library_noise(script, field):
    """Without a system FFmpeg LeRobot would log torchcodec's failed loads, a traceback each, before the help."""
    env = os.environ | {"HF_HUB_OFFLINE": "1"}
    runs = {args: subprocess.Popen([str(BIN / script), args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                   text=True, env=env) for args in ("--help", "--no_such_flag=1")}
    (help_out, help_err), (bad_out, bad_err) = (run.communicate(timeout=300) for run in runs.values())
    assert runs["--help"].returncode == 0 and help_out.startswith(f"usage: {script}") and field in help_out
    assert not help_err
    for noise in ("Traceback", "torchcodec", "WARNING"):
        assert noise not in help_out + bad_out + bad_err, noise
    assert runs["--no_such_flag=1"].returncode != 0 and not bad_out
    assert bad_err == f"{script}: error: unrecognized arguments: --no_such_flag=1\n"


def test_loss_plot_draws_the_record_as_lerobot_train_logs_it(tmp_path, monkeypatch):
    """Each point the mean of a --log_freq window of recorded steps, at its last; a step a resumed run recorded
    again counts by its last line, and a window the run did not finish is not drawn."""
    import matplotlib.axes

    from lerobot_policy_jepawam.cli.quickstart import _plot_losses

    record = tmp_path / "losses.jsonl"
    steps = [*range(1, 5), 3, 4, 5]  # resumed from step 2's checkpoint, then stopped at 5
    record.write_text("".join(json.dumps({"step": s, "loss": 1.0, "action_loss": s / 4 + (n > 4),
                                          "transition_loss": 0.5, "wm_weight": [0.1]}) + "\n"
                              for n, s in enumerate(steps, 1)))
    plotted, plot = [], matplotlib.axes.Axes.plot

    def spy(ax, x, y, **kwargs):
        plotted.append((list(x), list(y)))
        return plot(ax, x, y, **kwargs)

    monkeypatch.setattr(matplotlib.axes.Axes, "plot", spy)
    _plot_losses(record, 2, tmp_path / "loss.png", "the Fetch tasks")
    assert plotted == [([2, 4], [0.375, 1.875]), ([2, 4], [0.5, 0.5])]
    assert (tmp_path / "loss.png").stat().st_size > 0


def test_lerobot_eval_runs_into_its_directory_and_resumes_only_when_asked(tmp_path, monkeypatch):
    """The one lerobot-eval of the quickstart and the benchmarks: the checkpoint on the CPU with the caller's flags,
    its log beside its output; a finished evaluation is read again where the caller resumes, else run afresh."""
    runs = []

    def lerobot_eval(cmd, log):
        runs.append((cmd, log))
        out = Path(cmd[-1].removeprefix("--output_dir="))
        out.mkdir(parents=True)
        per_task = [{"task_group": "push", "task_id": 1, "metrics": {"successes": [0]}},
                    {"task_group": "push", "task_id": 0, "metrics": {"successes": [1, 0]}},
                    {"task_group": "reach", "task_id": 0, "metrics": {"successes": [1]}}]
        per_group = {"push": {"pc_success": 100 / 3}, "reach": {"pc_success": 100.0}}
        (out / "eval_info.json").write_text(json.dumps({"per_task": per_task, "per_group": per_group,
                                                        "overall": {"eval_s": 12.5}}))

    monkeypatch.setattr(evaluation, "run_cli", lerobot_eval)
    out = tmp_path / "eval" / "trained"
    got = evaluation.lerobot_eval(tmp_path / "ckpt", ["--seed=1000"], out)
    assert runs == [([str(BIN / "lerobot-eval"), f"--policy.path={tmp_path / 'ckpt'}", "--policy.device=cpu",
                      "--seed=1000", f"--output_dir={out}"], tmp_path / "eval" / "trained.log")]
    assert got == evaluation.Evaluation({"push": 100 / 3, "reach": 100.0},
                                        {"push": [True, False, False], "reach": [True]}, 12.5)
    assert evaluation.lerobot_eval(tmp_path / "ckpt", ["--seed=1000"], out, resume=True) == got and len(runs) == 1
    (out / "stale.mp4").write_bytes(b"")
    assert evaluation.lerobot_eval(tmp_path / "ckpt", ["--seed=1000"], out) == got and len(runs) == 2
    assert not (out / "stale.mp4").exists()


@pytest.mark.slow  # an interpreter importing LeRobot: ~20 s of CPU
def test_lerobot_train_lists_every_policy_field_in_its_help():
    """argparse formats each field's comment as its help, where a bare `%` (a comment's "3% of 60k") is a format
    code that crashes `--help`."""
    out = subprocess.run([str(BIN / "lerobot-train"), "--policy.type=jepa_wam", "--help"], capture_output=True,
                         text=True, timeout=300, env=os.environ | {"HF_HUB_OFFLINE": "1"})
    assert out.returncode == 0, out.stderr[-2000:]
    assert "--policy.scheduler_warmup_steps" in out.stdout and "--policy.loss_log" in out.stdout
