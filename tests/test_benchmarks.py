"""The benchmarks end to end on tiny models: latency (every row built in a process of its own) and the training
step with and without the feature cache, timed and written out; the training-loss figure's reading of a loss record
and of a log; and the drivers of the docs' tables, their pieces alone."""

import json
import os
import subprocess
import sys
from pathlib import Path

import psutil
import pytest
import torch

ROOT = Path(__file__).parents[1]  # where `python -m benchmarks.<name>` runs them
PARTS = ["jepa_wam.vjepa_encoder", "jepa_wam.qwen_trunk", "jepa_wam.dit_expert"]
ROWS = ["jepa_wam", "jepa_wam.trainable", "pi05", "vla_jepa", *PARTS]
COLUMNS = ("model | views | compute | median ms | min-max ms | x pi05 | GFLOP | GFLOP/s | peak RSS MB | build peak MB"
           " | weight MB")


@pytest.fixture(autouse=True)
def _benchmarks_importable(monkeypatch):
    """`benchmarks` is a package at the repository root, which `python -m pytest` puts on sys.path and a bare
    `pytest` does not."""
    monkeypatch.syspath_prepend(ROOT)


def _run(cmd: list[str], timeout: int) -> str:
    env = os.environ | {"HF_HUB_OFFLINE": "1"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        # The benchmark runs each model in a child of its own: kill those too, not just the parent.
        tree = psutil.Process(proc.pid)
        for p in [*tree.children(recursive=True), tree]:
            p.kill()
        pytest.fail(f"timed out after {timeout}s: {' '.join(cmd)}\n{proc.communicate()[0][-3000:]}")
    assert proc.returncode == 0, out[-3000:]
    return out


def printed_table(log: str) -> tuple[str, dict]:
    """The latency benchmark's printed header line and rows, {(model, views): {column: cell}}."""
    lines, columns = log.splitlines(), COLUMNS.split(" | ")
    start = lines.index(COLUMNS)
    rows = {}
    for line in lines[start + 1:]:
        cells = line.split(" | ")
        if len(cells) != len(columns):
            break
        rows[cells[0], int(cells[1])] = dict(zip(columns, cells))
    return lines[start - 1], rows


@pytest.mark.slow  # ~30 s of CPU: a process per row, the random backbones written first
def test_tiny_latency_benchmark(tmp_path):
    from lerobot_policy_jepawam.policies.jepa_wam.precision import describe_cpu

    out_json = tmp_path / "latency.json"
    # Three views here, two in the bf16 run below: each row is a process of its own, so one setting each.
    log = _run([sys.executable, "-m", "benchmarks.latency", "--tiny", "--repeats", "1", "--warmup", "0", "--views", "3",
                "--workdir", str(tmp_path / "backbones"), "--json", str(out_json)], timeout=120)
    report = json.loads(out_json.read_text())
    assert report["meta"]["random_init"] and report["meta"]["tiny"]
    assert "random initialisation" in log
    rows = {(row["model"], row["views"]): row for row in report["rows"]}
    assert sorted(rows) == sorted((model, 3) for model in ROWS)
    header, table = printed_table(log)
    assert header.endswith(describe_cpu()) and sorted(table) == sorted(rows)
    pi05_ms = rows["pi05", 3]["median_ms"]
    for name, row in rows.items():
        assert "error" not in row, f"{name}: {row.get('error')}"
        assert row["peak_rss_since"] == "built"  # Linux resets the high-water mark after building
        assert 0 < row["start_rss_mb"] < row["peak_rss_mb"]
        cells = table[name]
        assert row["min_ms"] <= row["median_ms"] <= row["max_ms"] and cells["median ms"] == f"{row['median_ms']:.1f}"
        assert float(cells["x pi05"]) == pytest.approx(row["median_ms"] / pi05_ms, abs=1e-3)
        assert float(cells["GFLOP/s"]) == pytest.approx(row["gflop"] / row["median_ms"] * 1e3, rel=2e-3)
    # FLOPs are counted, not timed: the deployed model is its parts and the glue between them, trainable or not.
    gflop = {model: row["gflop"] for (model, _), row in rows.items()}
    assert gflop["jepa_wam"] == gflop["jepa_wam.trainable"]
    assert sum(gflop[p] for p in PARTS) <= gflop["jepa_wam"] < 1.05 * sum(gflop[p] for p in PARTS)
    summary = report["summary"]["3"]
    assert summary["sum_of_parts_ms"] == pytest.approx(sum(rows[p, 3]["median_ms"] for p in PARTS))
    assert (f"3 views: jepa_wam / pi05 = {rows['jepa_wam', 3]['median_ms'] / pi05_ms:.3f}; jepa_wam / sum of parts "
            f"({summary['sum_of_parts_ms']:.1f} ms) = {summary['deployed_over_parts']:.3f}") in log
    in_process = rows["jepa_wam", 3]["parts_in_process_ms"]
    assert sorted(in_process) == sorted(PARTS)
    assert summary["deployed_over_parts_in_process"] == pytest.approx(
        rows["jepa_wam", 3]["median_ms"] / sum(in_process.values()))
    assert 0 < summary["rss_over_weights_without_libraries"] < summary["rss_over_weights"]


@pytest.mark.slow
def test_tiny_latency_benchmark_in_bf16(tmp_path):
    from lerobot_policy_jepawam.policies.jepa_wam.precision import cpu_has_native

    out_json = tmp_path / "latency.json"
    _run([sys.executable, "-m", "benchmarks.latency", "--tiny", "--repeats", "1", "--warmup", "0", "--views", "2",
          "--dtype", "bfloat16", "--models", "jepa_wam", "jepa_wam.trainable", "pi05", "jepa_wam.dit_expert",
          "--workdir", str(tmp_path / "backbones"), "--json", str(out_json)], timeout=120)
    rows = {row["model"]: row for row in json.loads(out_json.read_text())["rows"]}
    native = cpu_has_native(torch.bfloat16)
    jepa_wam = "bfloat16" if native else "float32"  # emulated bf16 is not used
    assert [rows[m]["compute_dtype"] for m in ("jepa_wam", "pi05", "jepa_wam.dit_expert")] == [jepa_wam, "bfloat16",
                                                                                               jepa_wam]
    assert rows["jepa_wam"]["deploy_only"] and not rows["jepa_wam.trainable"]["deploy_only"]
    # deploy_only holds the trained weights (the DiT's above all) in bf16 too, where bf16 is native.
    deployed, trainable = rows["jepa_wam"]["weight_mb"], rows["jepa_wam.trainable"]["weight_mb"]
    assert deployed < 0.8 * trainable if native else deployed == trainable


def test_tiny_train_step_benchmark(tmp_path):
    from lerobot_policy_jepawam.policies.jepa_wam.precision import describe_cpu
    out_json = tmp_path / "train_step.json"
    log = _run([sys.executable, "-m", "benchmarks.train_step", "--size", "tiny", "--steps", "1",
                "--warmup", "1", "--workdir", str(tmp_path), "--json", str(out_json)], timeout=120)
    (row,) = json.loads(out_json.read_text())
    assert "random initialisation" in log and row["size"] == "tiny"
    lines = log.splitlines()
    header = next(i for i, line in enumerate(lines) if line.startswith("JEPA-WAM training step"))
    assert lines[header].endswith(describe_cpu()) and f"computing in {row['compute_dtype']};" in lines[header]
    fly, cached = row["on_the_fly"], row["cached"]
    assert lines[header + 2].split() == [
        "tiny", "2", f"{fly['median_s']:.3f}", f"{cached['median_s']:.3f}", f"{row['ratio']:.2f}",
        f"{fly['gflop']:.0f}", f"{cached['gflop']:.0f}", f"{row['flop_ratio']:.2f}", f"{fly['samples_per_s']:.2f}",
        f"{cached['samples_per_s']:.2f}", f"{row['cache_build_s_per_frame']:.3f}"]
    for timed in (fly, cached):  # one timed step after the warmup one
        assert timed["min_s"] == timed["median_s"] == timed["max_s"]
        assert timed["samples_per_s"] == pytest.approx(row["batch_size"] / timed["median_s"])
    assert row["ratio"] == pytest.approx(row["cached"]["median_s"] / row["on_the_fly"]["median_s"])
    assert row["on_the_fly"]["gflop"] > row["cached"]["gflop"] > 0  # the cache removes the V-JEPA passes
    assert row["flop_ratio"] == pytest.approx(row["cached"]["gflop"] / row["on_the_fly"]["gflop"])


def test_training_losses_figure_reads_a_loss_record_or_else_a_log(tmp_path):
    """A jepa_wam run's panel comes from its loss record, averaged over `--window` steps; a run without one (LeRobot's
    act, diffusion) from its log, each record placed by its index: lerobot-train prints step 1025 as "step:1K"."""
    from benchmarks.training_losses import losses

    record = tmp_path / "losses.jsonl"
    record.write_text("".join(json.dumps({"step": s, "loss": s / 4, "action_loss": s / 8, "transition_loss": 0.5})
                              + "\n" for s in range(1, 5)))
    assert losses(record, 2) == ([2, 4], {"loss": [0.375, 0.875], "action_loss": [0.1875, 0.4375],
                                          "transition_loss": [0.5, 0.5]})
    lines = [f"INFO ot_train.py:641 step:{'1K' if n >= 1000 else n} smpl:1 ep:1 epch:0.1 loss:{1 / n:.3f} grdn:1.0 "
             f"lr:1e-04 l1_loss:{0.5 / n:.3f}" for n in range(500, 1501, 500)]
    log = tmp_path / "train.log"
    log.write_text("\n".join(["{'log_freq': 500, 'steps': 1500}", *lines]))
    assert losses(log, 2) == ([500, 1000, 1500], {"loss": [0.002, 0.001, 0.001], "l1_loss": [0.001, 0.001, 0.0]})
    with pytest.raises(ValueError, match="no training losses"):
        losses(record, 5)  # fewer steps than a window: lerobot-train would have logged none
    _run([sys.executable, "-m", "benchmarks.training_losses", f"--output={tmp_path / 'fig.png'}", "--window=2",
          f"jepa_wam={record}", f"ACT={log}"], timeout=120)
    assert (tmp_path / "fig.png").stat().st_size > 0


def test_mt10_benchmark_resumes_and_tabulates_what_is_evaluated(tmp_path, monkeypatch):
    """The MT10 driver's pieces that decide its table: a row's time per step from its calibration log, each task's
    evaluation kept and not rerun, per task, group and overall successes with Wilson intervals, and each row paired
    against the first on the same episodes."""
    from benchmarks import metaworld_mt10 as mt10

    stamps = ["12:00:00", "12:00:09", "12:00:11", "12:00:13"]  # steps 5-10 slow, as data first comes from disk
    log = "\n".join(f"INFO 2026-12-21 {t} ot_train.py:641 step:{5 * (n + 1)} smpl:8 loss:1.0 grdn:1.0"
                    for n, t in enumerate(stamps))
    assert mt10.seconds_per_step(log, 5, skip=2) == pytest.approx(0.4)  # steps 10-20
    with pytest.raises(ValueError, match="fewer than 4 training records"):
        mt10.seconds_per_step(log.splitlines()[0], 5, skip=2)

    calls = []
    assert mt10.done(tmp_path / "stage.json", lambda: calls.append(1) or {"k": 1}) == {"k": 1}
    assert mt10.done(tmp_path / "stage.json", lambda: calls.append(1) or {"k": 2}) == {"k": 1}
    assert calls == [1]

    def evaluated(row, task, wins):
        out = tmp_path / row / "eval" / task
        out.mkdir(parents=True)
        metrics = {"successes": [True] * wins + [False] * (50 - wins)}
        info = {"per_task": [{"task_group": task, "task_id": 0, "metrics": metrics}],
                "per_group": {task: {"pc_success": 2.0 * wins}}, "overall": {"eval_s": 61.4}}
        (out / "eval_info.json").write_text(json.dumps(info))
        return {"successes": metrics["successes"], "eval_s": 61}

    act = {"reach-v3": evaluated("act", "reach-v3", 25), "push-v3": evaluated("act", "push-v3", 0)}
    record = {"act": {"tasks": act,
                      "train": {"steps": 1200, "calibrated_s_per_step": 2.1, "train_minutes": 44.0,
                                "flags": ["--policy.type=act"]}},
              "jepa_wam": {"tasks": {"reach-v3": evaluated("jepa_wam", "reach-v3", 50)}}}
    # No checkpoint exists: a task already evaluated is read back, never run again.
    assert mt10.evaluate("act", "reach-v3", tmp_path) == record["act"]["tasks"]["reach-v3"]
    rows = {line.split(" | ")[0].strip("| "): line.split(" | ")[1:]
            for line in mt10.table(record, ["act", "jepa_wam"], ["reach-v3", "push-v3"]).splitlines()
            if line.startswith("| ")}
    assert rows["reach-v3 (easy)"] == ["25 / 50, 50 % [37–63]", "50 / 50, 100 % [93–100] |"]
    assert rows["**hard**"] == ["0 / 50, 0 % [0–7]", "not yet |"]
    assert rows["**all tasks**"] == ["25 / 100, 25 % [18–34]", "not yet |"]
    assert rows["act"] == ["1200", "8", "44.0 min", "2.1 |"]
    # Paired on reach's 50 shared episodes: jepa_wam solves the 25 act fails and act none that jepa_wam fails.
    assert rows["jepa_wam"] == ["1", "0", "25", "6e-08 |"]


def test_mt10_record_resumes_a_row_on_a_new_machine(tmp_path, monkeypatch):
    """The MT10 table's record outlives --output_dir: on a machine without it a row is trained again for its recorded
    steps, without calibrating, and only its unrecorded tasks are evaluated, each written to the record as it
    finishes; a checkpoint trained again that is not the recorded one stops the run by name."""
    from benchmarks import metaworld_mt10 as mt10

    monkeypatch.setattr(mt10, "prepare", lambda cfg, root: None)
    trainings, evaluations, weights = [], [], ["abc"]

    def train(row, root, budget_s, steps, seed):
        (root / row).mkdir(parents=True, exist_ok=True)
        trainings.append((row, steps))
        return {"steps": 10, "calibrated_s_per_step": 1.0, "train_minutes": 9.0, "flags": [], "checkpoint": weights[0]}

    def evaluate(row, task, root):
        evaluations.append(task)
        assert json.loads(path.read_text())["act"]["tasks"].keys() == {"reach-v3"} | set(evaluations[:-1])
        return {"successes": [True, False], "eval_s": 3}

    monkeypatch.setattr(mt10, "train", train)
    monkeypatch.setattr(mt10, "evaluate", evaluate)
    recorded = {"steps": 7, "calibrated_s_per_step": 2.0, "train_minutes": 44.0, "flags": [], "checkpoint": "abc"}
    path = tmp_path / "record.json"
    path.write_text(json.dumps({"act": {"train": recorded, "tasks": {"reach-v3": {"successes": [True, True],
                                                                                "eval_s": 2}}}}))
    table = mt10.run(tmp_path / "out", ["act"], 60.0, path, tasks="reach-v3,push-v3,drawer-open-v3",
                       rollouts="50")
    assert trainings == [("act", 7)] and evaluations == ["push-v3", "drawer-open-v3"]
    saved = json.loads(path.read_text())["act"]
    assert saved["train"] == recorded  # the recorded training stands: its steps, wall time and digest
    assert saved["tasks"]["drawer-open-v3"] == {"successes": [True, False], "eval_s": 3}
    assert "| **all tasks** | 4 / 6, 67 % [30–90] |" in table

    # A row the record lacks trains for the steps it is given; --steps must name rows that run.
    mt10.run(tmp_path / "out", ["diffusion"], 60.0, path, {"diffusion": 430}, tasks="reach-v3", rollouts="50")
    assert trainings[-1] == ("diffusion", 430)
    bad = subprocess.run([sys.executable, "-m", "benchmarks.metaworld_mt10", "--rows=act", "--steps=diffusion=4"],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert bad.returncode == 2 and "--steps: ['diffusion'] not in --rows ['act']" in bad.stderr

    with pytest.raises(SystemExit, match=r"--steps: act is recorded at 7 steps, not 99"):
        mt10.run(tmp_path / "out", ["act"], 60.0, path, {"act": 99}, tasks="reach-v3", rollouts="50")

    weights[0] = "def"
    (tmp_path / "out" / "act" / "train.json").unlink()
    refusal = r'act: its checkpoint \(def\) is not .* \(abc\)\. Training .* this one: CPU .* Remove "act"'
    with pytest.raises(SystemExit, match=refusal):
        mt10.run(tmp_path / "out", ["act"], 60.0, path, tasks="reach-v3,push-v3,drawer-open-v3",
                       rollouts="50")


def test_render_check_pairs_the_same_episodes_of_both_renders(tmp_path, monkeypatch, capsys):
    """The stock-against-fast render check: the first N episodes of each, paired; each stock task joins the MT10
    record as it finishes and is not run again, and a render of one setting apart joins it under its own key; no
    recorded row, too few episodes, a render that is not one or a checkpoint that is not the recorded row's is
    refused by name."""
    from benchmarks import metaworld_render as render

    fast, stock = [True, True, False, False], [True, False, True, False]
    assert render.pair_line("reach-v3", fast, stock) == \
        "| reach-v3 | 2 / 4, 50 % [15–85] | 2 / 4, 50 % [15–85] | 1 / 1 | 1 |"
    row, record = tmp_path / "mt10" / "jepa_wam", tmp_path / "record.json"

    def check(episodes, render_flag="stock"):
        monkeypatch.setattr(sys, "argv", ["metaworld_render.py", f"--mt10_dir={row.parent}", f"--record={record}",
                                          "--tasks=reach-v3", f"--episodes={episodes}", f"--render={render_flag}"])
        render.main()

    with pytest.raises(SystemExit, match="holds no jepa_wam row trained under .* --rows=jepa_wam first"):
        check(3)
    weights = row / render.CHECKPOINT / "model.safetensors"
    weights.parent.mkdir(parents=True)
    weights.write_bytes(b"weights")
    record.write_text(json.dumps({"jepa_wam": {"train": {"checkpoint": render.digest(weights.parent)},
                                               "tasks": {"reach-v3": {"successes": fast, "eval_s": 1}}}}))
    runs = []

    def evaluated(checkpoint, task, n, out, how):
        runs.append((task, out.parent.name, how))
        return {"successes": stock, "eval_s": 9}

    monkeypatch.setattr(render, "evaluate", evaluated)
    check(3)
    check(3)
    check(3, "480x0")
    assert runs == [("reach-v3", "eval_stock", "stock"), ("reach-v3", "eval_render_480x0", "480x0")]
    saved = json.loads(record.read_text())["jepa_wam"]
    assert saved["stock"]["reach-v3"] == saved["render_480x0"]["reach-v3"] == {"successes": stock, "eval_s": 9}
    assert render.env_flags("stock") == ["--env.type=metaworld"]
    assert render.env_flags("128x4096") == ["--env.type=jepawam_metaworld", "--env.image_size=128",
                                            "--env.shadow_size=4096", "--env.multisample=true"]
    assert render.env_flags("128x0-aliased")[1:] == ["--env.image_size=128", "--env.shadow_size=0",
                                                     "--env.multisample=false"]
    with pytest.raises(SystemExit, match=r"--render: 'big' must be `stock` or SIZExSHADOW"):
        check(3, "big")
    assert render.pair_line("reach-v3", fast[:3], stock[:3]) in capsys.readouterr().out
    with pytest.raises(SystemExit, match="jepa_wam's reach-v3 holds 4 episodes, fewer than --episodes=20"):
        check(20)
    weights.write_bytes(b"other weights")
    with pytest.raises(SystemExit, match="is not the checkpoint of the recorded jepa_wam row"):
        check(3)


def test_quickstart_seeds_pairs_both_policies_on_each_seeds_episodes(tmp_path, monkeypatch):
    """The quickstart's 2 × 50 evaluation: every (policy, seed, task) is evaluated once with the run's own env flags
    and joins the record as it finishes; the table pools both seeds per task and over the tasks and pairs trained
    with untrained; a run whose checkpoint is not the recorded one, a different --episodes and a run that has not
    finished are refused by name."""
    from benchmarks import quickstart_seeds as seeds

    run, record = tmp_path / "run", tmp_path / "record.json"
    with pytest.raises(SystemExit, match=r"results.json is missing: run `jepawam-quickstart --output_dir="):
        seeds.run(run, [2000, 3000], 4, record)
    flags = ["--env.type=jepawam_metaworld", "--env.image_size=128", "--env.task=reach-v3,push-v3"]
    run.mkdir()
    (run / "results.json").write_text(json.dumps({"plan": {"env": {"type": "metaworld"}, "tasks": "reach-v3,push-v3"},
                                                  "eval_env_flags": flags}))
    for policy, path in seeds.CHECKPOINTS.items():
        (run / path).mkdir(parents=True)
        (run / path / "model.safetensors").write_bytes(policy.encode())
    wins = {("trained", 2000, "reach-v3"): 4, ("trained", 3000, "reach-v3"): 3, ("untrained", 3000, "reach-v3"): 1}
    calls = []

    def evaluated(checkpoint, env_flags, task, seed, episodes, out):
        policy = "untrained" if "untrained" in checkpoint.parts else "trained"
        calls.append((policy, seed, task, out.relative_to(run).as_posix()))
        assert env_flags == flags and episodes == 4
        n = wins.get((policy, seed, task), 0)
        return {"successes": [True] * n + [False] * (4 - n), "eval_s": 1}

    monkeypatch.setattr(seeds, "evaluate", evaluated)
    table = seeds.run(run, [2000, 3000], 4, record)
    assert len(calls) == 8 and calls[0] == ("untrained", 2000, "reach-v3", "eval_seeds/untrained_2000/reach-v3")
    saved = json.loads(record.read_text())["metaworld"]
    assert saved["episodes"]["trained"]["3000"]["reach-v3"]["successes"] == [True] * 3 + [False]
    assert saved["checkpoints"]["trained"] == seeds.digest(run / seeds.CHECKPOINTS["trained"])
    rows = {line.split(" | ")[0].strip("| "): line.split(" | ")[1:] for line in table.splitlines()[2:]}
    # reach: untrained 1 / 8, trained 7 / 8 (4 at seed 2000, 3 at 3000), 6 episodes only the trained policy solves.
    assert rows["reach-v3"] == ["1 / 8, 12 % [2–47]", "7 / 8, 88 % [53–98]", "4 / 3", "+75", "6 / 0", "0.031 |"]
    assert rows["**all**"][2:4] == ["4 / 3", "+38"]
    assert seeds.run(run, [2000, 3000], 4, record) == table and len(calls) == 8  # all recorded: nothing runs

    with pytest.raises(SystemExit, match=r"--episodes: .* holds 4 episodes per seed for metaworld, not 50"):
        seeds.run(run, [2000, 3000], 50, record)
    (run / seeds.CHECKPOINTS["trained"] / "model.safetensors").write_bytes(b"retrained")
    with pytest.raises(SystemExit, match=r'is not the trained checkpoint whose episodes .* remove "metaworld"'):
        seeds.run(run, [2000, 3000], 4, record)


def test_quickstart_stock_pairs_both_checkpoints_on_the_stock_env_with_the_fast_render(tmp_path, monkeypatch):
    """The stock-render row: both checkpoints are evaluated once on LeRobot's own `--env.type=metaworld`, each
    evaluation joins the record as it finishes, and each is paired with the recorded fast-render episodes of the
    run's trained checkpoint at the same seed; a run without those episodes, or a stock-trained checkpoint that is
    not the recorded one, is refused by name."""
    from benchmarks import quickstart_stock as stock

    run, out, record = tmp_path / "run", tmp_path / "run_stock", tmp_path / "record.json"
    for root in (run, out):
        (root / stock.CHECKPOINTS["trained"]).mkdir(parents=True)
        (root / stock.CHECKPOINTS["trained"] / "model.safetensors").write_bytes(root.name.encode())
    monkeypatch.setattr(stock, "train_at_stock_render", lambda _, out_dir: out_dir / stock.CHECKPOINTS["trained"])
    with pytest.raises(SystemExit, match=r"no fast-render episodes of .* python -m benchmarks.quickstart_seeds --run="):
        stock.run(run, out, "reach-v3", 2000, 4, record)
    fast = [True, True, True, False]
    record.write_text(json.dumps({"metaworld": {
        "checkpoints": {"trained": stock.digest(run / stock.CHECKPOINTS["trained"])},
        "episodes": {"trained": {"2000": {"reach-v3": {"successes": fast, "eval_s": 1}}}}}}))
    with pytest.raises(SystemExit, match="holds no 4 fast-render episodes of push-v3 at seed 2000"):
        stock.run(run, out, "push-v3", 2000, 4, record)
    calls = []

    def evaluated(checkpoint, env_flags, task, seed, episodes, out_dir):
        calls.append(checkpoint.relative_to(tmp_path).parts[0])
        assert env_flags[0] == "--env.type=metaworld" and (task, seed) == ("reach-v3", 2000)  # LeRobot's own env
        return {"successes": [False, True, False, False] if calls[-1] == "run" else fast, "eval_s": 1}

    monkeypatch.setattr(stock, "evaluate", evaluated)
    table = stock.run(run, out, "reach-v3", 2000, 4, record)
    assert calls == ["run", "run_stock"]
    rows = [line.split(" | ") for line in table.splitlines()[2:]]
    assert rows[1] == ["| fast render", "LeRobot's stock env", "1 / 4, 25 % [5–70]", "2 / 0", "0.5 |"]
    assert rows[2] == ["| stock render", "LeRobot's stock env", "3 / 4, 75 % [30–95]", "0 / 0", "1 |"]
    saved = json.loads(record.read_text())["metaworld_stock"]
    assert saved["episodes"]["fast_trained"]["2000"]["reach-v3"]["successes"] == [False, True, False, False]
    assert stock.run(run, out, "reach-v3", 2000, 4, record) == table and len(calls) == 2  # recorded: nothing runs
    (out / stock.CHECKPOINTS["trained"] / "model.safetensors").write_bytes(b"retrained")
    with pytest.raises(SystemExit, match="is not the stock-trained checkpoint"):
        stock.run(run, out, "reach-v3", 2000, 4, record)


def test_metaworld_robustness_records_each_task_and_resumes_from_the_record(tmp_path, monkeypatch):
    from benchmarks import metaworld_robustness as bench
    from lerobot_policy_jepawam.sim.tasks import PERTURBATIONS

    mt10_record = {"jepa_wam": {"tasks": {"a-v3": {"successes": [True] * 4 + [False]},
                                          "b-v3": {"successes": [True] * 3 + [False] * 2}}}}
    assert bench.swept_tasks(mt10_record) == ["a-v3"]  # 80 % and up unperturbed
    calls = []

    def fake_cli(cmd, log):  # what jepawam-robustness leaves: one record per cell not yet recorded
        flags = dict(arg.removeprefix("--").split("=", 1) for arg in cmd[1:])
        calls.append(flags)
        out = Path(flags["output_dir"])
        for dimension in ["none", *flags["dimensions"].split(",")]:
            for level in [0] if dimension == "none" else map(int, flags["levels"].split(",")):
                path = out / "cells" / bench.cell_key(flags["env.task"], dimension, level)
                path = path.with_suffix(".json")
                if not path.is_file():
                    path.parent.mkdir(parents=True, exist_ok=True)
                    hits = [i < level for i in range(bench.EPISODES)]  # fewer failures at lower levels
                    path.write_text(json.dumps({"task": flags["env.task"], "dimension": dimension, "level": level,
                                                "successes": hits, "video_paths": [], "policy": "x"}))

    monkeypatch.setattr(bench, "run_cli", fake_cli)
    record_path = tmp_path / "record.json"
    record = {}
    bench.sweep(["jepa_wam", "act"], ["a-v3", "c-v3"], tmp_path / "mt10", record, record_path)
    # Stage by stage, robot init and background first; in a stage, task by task with every row on it.
    assert [(c["dimensions"], c["levels"], c["env.task"], c["policy.path"].split("/")[-5]) for c in calls] == [
        (dims, levels, task, row) for dims, levels in [
            ("robot,background", "3"), ("camera,language,light,noise,layout", "3"), ("camera,light", "1,2,3,4,5")]
        for task in ("a-v3", "c-v3") for row in ("jepa_wam", "act")]
    assert calls[0]["policy.deploy_only"] == "true" and "policy.deploy_only" not in calls[1]
    assert (tmp_path / "mt10" / "robustness_table.md").is_file()
    saved = json.loads(record_path.read_text())["jepa_wam"]
    assert len(saved) == 2 * (1 + len(PERTURBATIONS) + 2 * 4) and "video_paths" not in saved["a-v3/camera_3"]
    assert saved["a-v3/light_5"]["successes"].count(True) == 5
    # A new machine: the record's cells come back as the CLI's records, naming its own checkpoint.
    other = tmp_path / "other"
    bench.restore(saved, other / "jepa_wam" / "robustness", other / "ckpt")
    restored = json.loads((other / "jepa_wam" / "robustness" / "cells" / "a-v3" / "camera_3.json").read_text())
    assert restored["policy"] == str((other / "ckpt").resolve()) and restored["successes"] == saved["a-v3/camera_3"][
        "successes"]
    text = bench.table({"jepa_wam": saved}, ["jepa_wam", "act"], ["a-v3"])
    assert "| jepa_wam | 0 [0–16] | 15 [5–36] |" in text  # ID: level 0 solves none of 20; camera 3: 3 of 20
    assert "not yet" in text and "79.2" in text
    assert "| a-v3 | jepa_wam | 0 | 3 | 3 | 3 | 3 | 3 | 3 | 3 |" in text and "| a-v3 | act | – | – |" in text


def test_lambda_seeds_pair_both_rows_per_seed_and_pooled_and_resume(tmp_path, monkeypatch):
    """The λ_wm driver: each seed's two rows train with that seed on the shared encoder and cache, are evaluated task
    by task into the record as each finishes, and resume from it; the table pairs the rows per seed and pooled."""
    from benchmarks import metaworld_lambda as bench
    from benchmarks import metaworld_mt10 as mt10

    stages, trainings, evaluations = [], [], []
    monkeypatch.setattr(mt10, "prepare_demos", lambda cfg, root: stages.append(("demos", root)))
    monkeypatch.setattr(mt10, "cache_features", lambda root: stages.append(("features", root)))
    monkeypatch.setattr(bench, "pretrain_encoder", lambda root, steps: stages.append(("encoder", steps)) or {
        "sha256": "enc", "loss": 0.5})
    (tmp_path / "mt10" / "data").mkdir(parents=True)
    (tmp_path / "mt10" / "backbones" / bench.QWEN_DIR).mkdir(parents=True)
    (tmp_path / "out" / "features").mkdir(parents=True)

    def train(row, root, budget_s, steps, seed):
        assert (root / "features").resolve() == (tmp_path / "out" / "features").resolve()
        assert (root / "backbones" / bench.QWEN_DIR).resolve() == (tmp_path / "mt10" / "backbones" / "qwen").resolve()
        (root / row / mt10.CHECKPOINT).mkdir(parents=True)
        (root / row / mt10.CHECKPOINT / "model.safetensors").touch()
        trainings.append((row, steps, seed))
        return {"steps": steps, "calibrated_s_per_step": None, "train_minutes": 1.0, "flags": [],
                "checkpoint": f"{row}{seed}"}

    def evaluate(row, task, root):
        evaluations.append((root.name, row, task))
        # λ_wm = 0.5 solves the first half of each task's 4 episodes, λ_wm = 0 the first one alone
        return {"successes": [i < (2 if row == "jepa_wam" else 1) for i in range(4)], "eval_s": 1}

    monkeypatch.setattr(mt10, "train", train)
    monkeypatch.setattr(mt10, "evaluate", evaluate)
    monkeypatch.setattr(mt10, "EPISODES", 4)
    monkeypatch.setattr(mt10, "RECORD", tmp_path / "mt10.json")  # the random stand-in's rows: reach alone so far
    mt10.RECORD.write_text(json.dumps({row: {"tasks": {"reach-v3": {"successes": [True] * 4}}} for row in bench.ROWS}))
    path = tmp_path / "record.json"
    table = bench.run(tmp_path / "mt10", tmp_path / "out", [1, 2], 30, 20, path, tasks="reach-v3,push-v3")
    assert ("encoder", 20) in stages and trainings == [("jepa_wam", 30, 1), ("jepa_wam_lambda0", 30, 1),
                                                        ("jepa_wam", 30, 2), ("jepa_wam_lambda0", 30, 2)]
    assert len(evaluations) == 8 and evaluations[0] == ("seed1", "jepa_wam", "reach-v3")
    saved = json.loads(path.read_text())
    assert saved["encoder"]["sha256"] == "enc" and saved["seeds"]["2"]["jepa_wam_lambda0"]["train"]["checkpoint"] == (
        "jepa_wam_lambda02")
    rows = {line.split(" | ")[0]: line.split(" | ")[1:] for line in table.splitlines()}
    # per seed 4 of 8 against 2 of 8, the two λ_wm = 0 solves among λ_wm = 0.5's: 2 discordant pairs, p = 0.5
    assert rows["| MetaWorld-pretrained, seed 1"] == ["4 / 8, 50 % [22–78]", "2 / 8, 25 % [7–59]", "2 / 0",
                                                       "0.5 |"]
    assert rows["| **MetaWorld-pretrained, 2 seeds pooled**"][:3] == ["8 / 16, 50 % [28–72]",
                                                                      "4 / 16, 25 % [10–49]", "4 / 0"]
    assert rows["| random stand-in (the MT10 table's rows), seed 1"][:2] == ["not yet", "not yet"]

    # Resumed: nothing trains or is evaluated again; another encoder is refused by name.
    bench.run(tmp_path / "mt10", tmp_path / "out", [1, 2], 30, 20, path, tasks="reach-v3,push-v3")
    assert len(trainings) == 4 and len(evaluations) == 8
    monkeypatch.setattr(bench, "pretrain_encoder", lambda root, steps: {"sha256": "other"})
    with pytest.raises(SystemExit, match=r'is not the recorded encoder \(enc\); remove "encoder"'):
        bench.run(tmp_path / "mt10", tmp_path / "out", [1], 30, 20, path, tasks="reach-v3,push-v3")


@pytest.mark.slow
def test_throughput_settings_reach_asynchronous_envs_workers():
    """LeRobot starts asynchronous envs' workers by forkserver, which inherit no patch of this process: a setting's
    episode cap and reflections travel in the env config, so the workers' envs stop as it says (and, by the same
    `set_render`, render as it says: checked in process, where the scene can be read)."""
    import mujoco

    from benchmarks.eval_throughput import ThroughputEnvConfig

    config = ThroughputEnvConfig(task="reach-v3", image_size=32, multisample=False, reflections=True, cap=7)
    vec = config.create_envs(n_envs=2, use_async_envs=True)["reach-v3"][0]
    try:
        assert vec.call("_max_episode_steps") == (7, 7)
    finally:
        vec.close()
    for reflections in (True, False):
        config.reflections = reflections
        env = config.create_envs(n_envs=1)["reach-v3"][0].envs[0]
        scene = env._env.mujoco_renderer._get_viewer(env._env.render_mode).scn
        assert scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] == reflections and env._max_episode_steps == 7
        env.close()
