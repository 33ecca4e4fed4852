"""examples/: each script run at tiny size on its own code path, and checked by what it writes or returns. One chain on
LeRobot's MetaWorld: expert demos -> train_local_dataset.py (through its feature cache) -> the checkpoint that
load_and_act.py, evaluate_metaworld.py and realtime_chunking_rollout.py load."""

import importlib.util
import json
import logging
import re
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from helpers import _run, tiny_overrides

EXAMPLES = Path(__file__).parents[1] / "examples"
TASK, REPO_ID, IMAGE = "reach-v3", "local/jepawam_examples", 64  # the tiny V-JEPA's input size
DELAY = 1  # the RTC rollout's inference delay, in control ticks


def example(name: str):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# The tiny model's matmuls are too small to split: on a loaded 2-core machine two OpenMP threads spin, and a chunk took
# 400 ms instead of 8 (measured). The scripts run on one, in this process and in their own.
@pytest.fixture
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def run_script(name: str, *args: str, cwd: Path) -> str:
    """`python examples/<name>.py *args` -> its output; a failure shows it."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("OMP_NUM_THREADS", "1")
        return _run([sys.executable, str(EXAMPLES / f"{name}.py"), *args], cwd)


def test_defaults_are_the_papers_and_readmes(tmp_path, monkeypatch):
    script = example("train_local_dataset")
    train = script.parse(script.TrainLocalConfig, ["--dataset.repo_id=local/data"])
    policy = train.policy
    assert (policy.vjepa_preset, policy.qwen_model, policy.use_lora, policy.action_expert_layers) == (
        "vit_large", "Qwen/Qwen2.5-0.5B", True, 16)
    assert (policy.chunk_size, policy.future_offset, policy.transition_loss_weight) == (8, 31, 0.5)
    assert (train.steps, train.batch_size, train.cache_dir) == (60_000, 16, None)

    from lerobot_policy_jepawam.policies.jepa_wam.configuration_jepawam import JepaWamConfig
    from lerobot_policy_jepawam.sim.metaworld import metaworld_tasks

    JepaWamConfig(preset="metaworld").save_pretrained(tmp_path)  # all --policy.path needs here: its config
    monkeypatch.setattr(sys, "argv", ["evaluate_metaworld.py", f"--policy.path={tmp_path}"])
    cfg = example("evaluate_metaworld").config()
    assert cfg.env.type == "metaworld" and cfg.env.task.split(",") == metaworld_tasks("mt10")
    assert (cfg.eval.n_episodes, cfg.eval.batch_size) == (50, 10) and cfg.policy.type == "jepa_wam"


@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> Path:
    """Two expert episodes through LeRobot's env at the tiny encoder's render, as jepawam-demos writes them."""
    from lerobot_policy_jepawam.sim.demos import record_metaworld
    from lerobot_policy_jepawam.sim.metaworld import JepaWamMetaworldEnvConfig

    root = tmp_path_factory.mktemp("examples") / "data"
    record_metaworld(JepaWamMetaworldEnvConfig(task=TASK, image_size=IMAGE), {TASK: 2}, REPO_ID, root)
    return root


@pytest.fixture(scope="module")
def trained(demos, backbones, tmp_path_factory) -> dict:
    """`python examples/train_local_dataset.py` for 2 steps, with the tiny backbones and LeRobot's MetaWorld preset."""
    tmp = tmp_path_factory.mktemp("train")
    flags = [f"--policy.{k}={v}" for k, v in tiny_overrides(backbones).items()]
    log = run_script("train_local_dataset", f"--dataset.repo_id={REPO_ID}", f"--dataset.root={demos}",
                     "--policy.preset=metaworld", *flags, "--policy.device=cpu", "--steps=2", "--batch_size=2",
                     "--save_freq=2", "--num_workers=0", f"--cache_dir={tmp / 'cache'}", f"--output_dir={tmp / 'out'}",
                     cwd=tmp)
    return {"checkpoint": tmp / "out" / "checkpoints" / "last" / "pretrained_model", "cache": tmp / "cache", "log": log}


@pytest.mark.slow
def test_train_writes_a_checkpoint_trained_on_its_feature_cache(trained):
    checkpoint = trained["checkpoint"]
    assert f"trained policy: {checkpoint}" in trained["log"] and checkpoint.resolve().parent.name == "000002"
    assert (checkpoint / "model.safetensors").stat().st_size > 0 and (checkpoint / "qwen" / "tokenizer.json").is_file()
    run = json.loads((checkpoint / "train_config.json").read_text())
    assert run["steps"] == 2 and run["dataset"]["repo_id"] == REPO_ID
    # The preset filled in the camera; the command line's chunk stayed; nowhere to push, so nothing pushed.
    assert run["policy"]["camera_keys"] == ["observation.image"] and run["policy"]["chunk_size"] == 4
    assert run["policy"]["feature_cache"] == str(trained["cache"]) and run["policy"]["push_to_hub"] is False
    meta = json.loads((trained["cache"] / "meta.json").read_text())
    assert meta["dataset"]["total_frames"] > 0 and meta["contents"] == ["current", "target"]


@pytest.mark.slow
def test_load_and_act_acts_on_the_episode_asked_for(trained, demos, capsys, one_thread):
    actions = example("load_and_act").main([f"--path={trained['checkpoint']}", f"--dataset.repo_id={REPO_ID}",
                                            f"--dataset.root={demos}", "--episode=1", "--steps=5", "--device=cpu"])
    assert actions.shape == (5, 4) and torch.isfinite(actions).all() and actions.abs().sum() > 0
    table = pd.concat(pd.read_parquet(p) for p in sorted((demos / "data").rglob("*.parquet")))
    recorded = np.stack(table[table.episode_index == 1].action.to_numpy()[:5]).astype(np.float32)
    printed = [line for line in capsys.readouterr().out.splitlines() if line.startswith("step")]
    assert len(printed) == 5 and all(str(row.round(3)) in line for row, line in zip(recorded, printed, strict=True))


@pytest.mark.slow
def test_evaluate_metaworld_reports_the_episodes_asked_for(trained, tmp_path, monkeypatch, capsys, one_thread):
    monkeypatch.setattr(sys, "argv", [
        "evaluate_metaworld.py", f"--policy.path={trained['checkpoint']}", "--policy.device=cpu",
        "--policy.deploy_only=true", "--env.type=jepawam_metaworld", f"--env.task={TASK}", f"--env.image_size={IMAGE}",
        "--eval.n_episodes=1", "--eval.batch_size=1", "--eval.use_async_envs=false", f"--output_dir={tmp_path}"])
    root = logging.getLogger()
    handlers, level = root.handlers[:], root.level
    try:
        table = example("evaluate_metaworld").main()
    finally:  # LeRobot's init_logging replaced the root logger's handlers, pytest's among them
        root.handlers[:] = handlers
        root.setLevel(level)
    info = json.loads((tmp_path / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1 and list(info["per_group"]) == [TASK]
    assert (tmp_path / "videos" / f"{TASK}_0" / "eval_episode_0.mp4").stat().st_size > 0
    # The task, its difficulty (reach-v3 is an easy one) and all tasks, each with lerobot-eval's success.
    success, out = info["per_group"][TASK]["pc_success"], capsys.readouterr().out
    assert table == {name: {"pc_success": success, "n_episodes": 1} for name in (TASK, "easy", "all")}
    for name in table:
        assert re.search(rf"^{name}\s+{success:.1f} % success of 1 episodes$", out, re.MULTILINE), (name, out[-2000:])


@pytest.mark.slow
def test_realtime_chunking_continues_the_previous_chunk(trained, tmp_path, monkeypatch, one_thread):
    """Each guided chunk, over the actions executed while it was inferred, stays far closer to them than the same
    draw of noise sampled without guidance, and the script reports those gaps."""
    from lerobot_policy_jepawam.policies.jepa_wam.modeling_jepawam import JepaWamPolicy

    calls, original = [], JepaWamPolicy.predict_action_chunk

    def predict(policy, batch, noise=None, **rtc):
        noise = torch.randn(1, policy.config.chunk_size, policy.config.action_dim)
        chunk = original(policy, batch, noise, **rtc)
        leftover = rtc.get("prev_chunk_left_over")
        if leftover is not None:
            free = original(policy, batch, noise)
            calls.append({k: float((c[0, :DELAY] - leftover[:DELAY]).abs().max()) for k, c in [("rtc", chunk),
                                                                                              ("free", free)]})
        assert torch.isfinite(chunk).all()
        return chunk

    monkeypatch.setattr(JepaWamPolicy, "predict_action_chunk", predict)
    monkeypatch.setattr(sys, "argv", [
        "realtime_chunking_rollout.py", f"--policy.path={trained['checkpoint']}", "--policy.device=cpu",
        "--policy.deploy_only=true", "--env.type=jepawam_metaworld", f"--env.task={TASK}", f"--env.image_size={IMAGE}",
        "--eval.n_episodes=1", f"--inference_delay={DELAY}", "--rtc.execution_horizon=3", f"--output_dir={tmp_path}",
        "--policy.n_action_steps=4"])  # the whole chunk, as MetaWorld's preset executes it
    results = example("realtime_chunking_rollout").main()
    assert json.loads((tmp_path / "rtc_rollout.json").read_text()) == results
    (run,) = results[f"{TASK}/0"]
    # A chunk of 4 every 3 ticks, not 4: each lands while its predecessor still holds the action executed meanwhile,
    # and each but the first is guided by it.
    assert 0 < run["ticks"] <= 500 and abs(len(calls) - run["ticks"] / 3) <= 1
    assert run["prefix_gaps"] == pytest.approx([c["rtc"] for c in calls][: len(run["prefix_gaps"])], abs=1e-6)
    assert len(run["prefix_gaps"]) >= len(calls) - 1
    rtc, free = (np.mean([c[k] for c in calls]) for k in ("rtc", "free"))
    assert free > 0.1 and rtc < 0.25 * free, (rtc, free)
