"""LeRobot's MetaWorld: demonstrations from its env and experts in the hub dataset's schema, the fast render's
view against LeRobot's own, and a jepa_wam trained on 128-px frames acting on frames of other sizes, LeRobot's
stock 480-px ones included."""

import json
import logging
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import BIN, _run, tiny_overrides
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.envs.configs import MetaworldEnv as MetaworldEnvConfig
from lerobot.utils.constants import ACTION, OBS_IMAGE, OBS_STATE

from lerobot_policy_jepawam.data.statistics import read_frames
from lerobot_policy_jepawam.policies.jepa_wam.configuration_jepawam import JepaWamConfig
from lerobot_policy_jepawam.sim.metaworld import JepaWamMetaworldEnvConfig, metaworld_tasks

# The experts' quickest easy task, and one whose every action exceeds [-1, 1] before MetaWorld clips it.
TASKS = ["reach-v3", "button-press-topdown-v3"]
REPO_ID = "local/jepawam_metaworld"
# lerobot/metaworld_mt50's meta/info.json (format v3.0, 80 fps) but the frame size, 480 there.
HUB_FEATURES = {
    "observation.image": {"dtype": "image", "shape": [3, 128, 128], "names": ["channels", "height", "width"]},
    "observation.state": {"dtype": "float32", "shape": [4], "names": {"axes": None}},
    "observation.environment_state": {"dtype": "float32", "shape": [39], "names": ["keypoints"]},
    "action": {"dtype": "float32", "shape": [4], "names": {"axes": ["x", "y", "z", "gripper"]}},
    "next.reward": {"dtype": "float32", "shape": [1], "names": None},
    "next.success": {"dtype": "bool", "shape": [1], "names": None},
    "task_id": {"dtype": "int16", "shape": [1], "names": None},
    **{name: {"dtype": dtype, "shape": [1], "names": None} for name, dtype in [
        ("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"), ("index", "int64"),
        ("task_index", "int64")]},
}


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    """`jepawam-demos` on two tasks x 2 episodes through LeRobot's env at the fast render: (root, terminal)."""
    tmp = tmp_path_factory.mktemp("metaworld")
    root = tmp / "data"
    log = _run([str(BIN / "jepawam-demos"), "--env.type=jepawam_metaworld", f"--env.task={','.join(TASKS)}",
                "--num_episodes=2", f"--root={root}"], tmp)
    return root, log


def test_tasks_are_v3_names_and_groups():
    assert len(metaworld_tasks("mt10")) == 10 and metaworld_tasks("mt10")[:2] == ["reach-v3", "push-v3"]
    assert len(metaworld_tasks("easy")) == 28 and len(metaworld_tasks("very_hard")) == 5
    hard = metaworld_tasks("hard")
    assert metaworld_tasks(" push-v3, hard") == ["push-v3"] + [t for t in hard if t != "push-v3"]  # in order, once
    for bad in ("metaworld-push-v2", "push-v2", ""):
        with pytest.raises(ValueError, match="`env.task`"):
            metaworld_tasks(bad)


@pytest.mark.slow
def test_demos_are_lerobots_frames_in_the_hub_schema(demos):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.envs.metaworld import TASK_DESCRIPTIONS
    from lerobot.envs.utils import preprocess_observation

    root, log = demos
    for task in TASKS:
        assert f"expert success: {task} 100% (2/2 episodes kept)" in log
    for noise in ("Traceback", "Warning", "warn(", "Creating Meta-World"):
        assert noise not in log, f"jepawam-demos' terminal shows {noise!r}"
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["fps"] == 80 and info["codebase_version"] == "v3.0"
    assert {k: {f: v[f] for f in ("dtype", "shape", "names")} for k, v in info["features"].items()} == HUB_FEATURES
    ds = LeRobotDataset(REPO_ID, root=root)
    assert set(ds.meta.tasks.index) == {TASK_DESCRIPTIONS[t] for t in TASKS} and ds.meta.total_episodes == 4
    columns = read_frames(root, info["features"], [ACTION, "next.success"])
    actions, successes = columns[ACTION], columns["next.success"][:, 0]
    assert np.abs(actions).max() == 1.0  # clipped as executed, and some were clipped

    # The first episode replayed through lerobot-eval's env, seed and protocol: the same frames, and its recorded
    # actions succeed on its last step.
    env = JepaWamMetaworldEnvConfig(task=TASKS[0]).create_envs(n_envs=1)[TASKS[0]][0]
    obs, _ = env.reset(seed=[0])
    length = int(ds.meta.episodes["length"][0])
    first = ds[0]
    seen = preprocess_observation(obs)
    assert torch.equal(seen[OBS_IMAGE][0], first[OBS_IMAGE]) and torch.allclose(seen[OBS_STATE][0],
                                                                                 first[OBS_STATE])
    assert torch.allclose(first["observation.environment_state"][:4], first[OBS_STATE])  # the raw obs begins so
    for t in range(length):
        _, _, terminated, _, step_info = env.step(actions[t][None])
        assert bool(terminated[0]) == bool(step_info["is_success"][0]) == (t == length - 1) == bool(successes[t])
    env.close()


@pytest.mark.slow
def test_the_position_probe_reads_a_tasks_goal_off_the_raw_observation(demos, tmp_path):
    """benchmarks/position_probe.py on MetaWorld demos: one task's frames, its goal from MetaWorld's raw observation
    (the mean's error printed as a baseline) and a probe on the frames' pixels; an unknown task is named."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.envs.metaworld import TASK_DESCRIPTIONS

    root, _ = demos
    script = [sys.executable, str(Path(__file__).parents[1] / "benchmarks" / "position_probe.py"), f"--root={root}",
              "--target=metaworld_goal", "--held_out=2", "--steps=20"]
    log = _run([*script, f"--task={TASK_DESCRIPTIONS[TASKS[0]]}", "--pixels"], tmp_path)
    meta = LeRobotDatasetMetadata(REPO_ID, root=root)
    frames = read_frames(root, meta.features, ["observation.environment_state", "episode_index", "task_index"])
    reach = frames["task_index"][:, 0] == meta.tasks["task_index"][TASK_DESCRIPTIONS[TASKS[0]]]
    goal, episode = frames["observation.environment_state"][reach, 36:39], frames["episode_index"][reach, 0]
    test = episode % 2 == 1
    mean_error = np.sqrt(((goal[test] - goal[~test].mean(0)) ** 2).sum(1).mean()) * 100
    assert f"{reach.sum()} frames, {test.sum()} held out; predicting the mean: position {mean_error:.1f} cm" in log
    errors = re.search(r"8x8-pixel patches: position ([\d.]+) cm, offset from the effector ([\d.]+) cm", log)
    assert errors and all(np.isfinite(float(e)) for e in errors.groups())

    wrong = subprocess.run([*script, "--task=reach"], capture_output=True, text=True)
    assert wrong.returncode != 0 and "--task='reach' is not one of the dataset's tasks" in wrong.stderr


def _frames(env_cfg, seed: int = 7) -> tuple[np.ndarray, np.ndarray]:
    """The frame after a seeded reset through `lerobot-eval`'s path, then the same with the lights casting no shadows
    (MuJoCo's own switch, not the shadow map's size)."""
    env = env_cfg.create_envs(n_envs=1)[env_cfg.task][0]
    env.reset(seed=[seed])
    lerobot_env = env.envs[0]
    frame = lerobot_env.render()
    lerobot_env._env.model.light_castshadow[:] = 0
    unshadowed = lerobot_env.render()
    env.close()
    return frame, unshadowed


def test_the_fast_render_keeps_lerobots_view():
    """At LeRobot's settings our env renders LeRobot's frame; without the shadow map, LeRobot's frame with its lights
    casting none; at 128 px, LeRobot's frame downsampled (a moved or unflipped camera differs by ~50 levels)."""
    from lerobot_policy_jepawam.models.vjepa import resize

    stock, stock_unshadowed = _frames(MetaworldEnvConfig(task="push-v3"))
    assert stock.shape == (480, 480, 3) and not np.array_equal(stock, stock_unshadowed)
    settings = {"lerobot": (480, 4096), "no shadows": (480, 0), "small": (128, 4096)}
    ours = {name: _frames(JepaWamMetaworldEnvConfig(task="push-v3", image_size=size, shadow_size=shadows))[0]
            for name, (size, shadows) in settings.items()}
    assert np.array_equal(ours["lerobot"], stock) and np.array_equal(ours["no shadows"], stock_unshadowed)
    downsampled = resize(torch.from_numpy(stock.copy()).permute(2, 0, 1).float()[None] / 255, (128, 128))
    diff = np.abs(ours["small"] / 255 - downsampled[0].permute(1, 2, 0).numpy()) * 255
    assert ours["small"].shape == (128, 128, 3) and diff.mean() < 4, diff.mean()


def test_the_fast_render_draws_no_reflection_and_multisamples_as_asked():
    """Reflections are off (no corner2 view shows one: benchmarks/metaworld_frames.py); without multisampling the
    frame is the same scene with aliased edges, a pixel's mean change a few levels, not another view."""
    import mujoco

    config = JepaWamMetaworldEnvConfig(task="push-v3")
    env = config.create_envs(n_envs=1)["push-v3"][0]
    viewer = env.envs[0]._env.mujoco_renderer._get_viewer("rgb_array")
    assert not viewer.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] and viewer.con.offSamples > 0
    env.close()
    smooth = _frames(config)[0].astype(np.int16)
    aliased = _frames(JepaWamMetaworldEnvConfig(task="push-v3", multisample=False))[0]
    change = np.abs(smooth - aliased).mean()
    assert 0 < change < 5, change


def test_env_config_is_lerobots_with_render_settings_only():
    import draccus
    from lerobot.envs.configs import EnvConfig

    @dataclass
    class Eval:
        env: EnvConfig

    cfg = draccus.parse(Eval, args=["--env.type=jepawam_metaworld", "--env.task=reach-v3", "--env.image_size=96"]).env
    stock = MetaworldEnvConfig(task="reach-v3")
    assert isinstance(cfg, MetaworldEnvConfig) and cfg.features_map == stock.features_map and cfg.fps == stock.fps
    assert cfg.features["pixels/top"].shape == (96, 96, 3) and cfg.features["agent_pos"] == stock.features["agent_pos"]
    with pytest.raises(ValueError, match="env.image_size"):
        JepaWamMetaworldEnvConfig(image_size=0)


def test_a_frame_of_another_size_is_resized_as_the_encoder_does(make_config, caplog):
    from lerobot_policy_jepawam.models.vjepa import resize
    from lerobot_policy_jepawam.policies.jepa_wam import camera_frames as module
    from lerobot_policy_jepawam.policies.jepa_wam.modeling_jepawam import JepaWamPolicy

    config = make_config(camera_keys=[OBS_IMAGE], input_features={
        OBS_IMAGE: PolicyFeature(FeatureType.VISUAL, (3, 48, 48)), OBS_STATE: PolicyFeature(FeatureType.STATE, (6,))})
    module._log_resize.cache_clear()
    big = torch.rand(1, 3, 96, 96)
    with caplog.at_level(logging.WARNING):
        for _ in range(2):
            current, _ = module.camera_frames(config, {OBS_IMAGE: big})
    assert torch.equal(current[:, 0], resize(big, (48, 48)))
    assert [r.getMessage() for r in caplog.records if "trained on" in r.getMessage()] == [
        "`observation.image` arrives at 96x96, the policy was trained on 48x48 frames: each is resized to that; a "
        "render unlike the one trained on can cost success."]
    with pytest.raises(ValueError, match="aspect ratio, H:W = 48:48"):
        module.camera_frames(config, {OBS_IMAGE: torch.rand(1, 3, 96, 64)})
    policy = JepaWamPolicy(config)
    policy.eval()
    action = policy.select_action({OBS_IMAGE: big, OBS_STATE: torch.zeros(1, 6), "task": ["Reach a goal position"]})
    assert action.shape == (1, 4)


def test_the_metaworld_preset_spans_the_papers_seconds_at_80_fps():
    """LIBERO (20 Hz): H = 8 and δ = 31 frames; MetaWorld runs at 80 fps."""
    config = JepaWamConfig(preset="metaworld")
    assert config.camera_keys == [OBS_IMAGE]
    assert config.chunk_size / 80 == config.n_action_steps / 80 == 8 / 20 and config.future_offset / 80 == 31 / 20


@pytest.mark.slow
def test_async_envs_render_in_their_workers():
    env = JepaWamMetaworldEnvConfig(task="reach-v3", image_size=64).create_envs(n_envs=2, use_async_envs=True)
    vec = env["reach-v3"][0]
    obs, _ = vec.reset(seed=[0, 1])
    assert obs["pixels"].shape == (2, 64, 64, 3) and not np.array_equal(obs["pixels"][0], obs["pixels"][1])
    vec.close()


@pytest.mark.slow
def test_trained_at_128_px_then_evaluated_at_other_sizes(demos, backbones, tmp_path):
    """lerobot-train on the demos with `--policy.preset=metaworld` (its camera without `--policy.camera_keys`), then
    lerobot-eval for one 500-step episode at 256 px, and LeRobot's stock env (480 px) through the functions
    lerobot-eval calls. (Stock `lerobot-eval --env.type=metaworld` for a 500-step episode renders 1,000 frames with
    MetaWorld's 4096² shadow map: minutes on 2 cores, past what CI affords.)"""
    from lerobot.envs.utils import preprocess_observation
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_policy_jepawam.policies.jepa_wam.modeling_jepawam import JepaWamPolicy

    root, _ = demos
    flags = [f"--policy.{k}={v}" for k, v in tiny_overrides(backbones).items()]
    train = tmp_path / "train"
    _run([str(BIN / "lerobot-train"), "--policy.type=jepa_wam", "--policy.preset=metaworld", *flags,
          "--policy.device=cpu", "--policy.push_to_hub=false", f"--dataset.repo_id={REPO_ID}",
          f"--dataset.root={root}", "--batch_size=2", "--num_workers=0", "--steps=3", "--save_freq=3",
          "--log_freq=1", "--wandb.enable=false", f"--output_dir={train}"], tmp_path)
    checkpoint = train / "checkpoints" / "last" / "pretrained_model"
    assert json.loads((checkpoint / "config.json").read_text())["camera_keys"] == [OBS_IMAGE]
    out = tmp_path / "eval"
    log = _run([str(BIN / "lerobot-eval"), f"--policy.path={checkpoint}", "--policy.device=cpu",
                "--env.type=jepawam_metaworld", "--env.task=reach-v3", "--env.image_size=256", "--eval.n_episodes=1",
                "--eval.batch_size=1", f"--output_dir={out}"], tmp_path)
    assert json.loads((out / "eval_info.json").read_text())["overall"]["n_episodes"] == 1
    assert len(re.findall(r"arrives at 256x256, the policy was trained on 128x128", log)) == 1, log[-3000:]

    policy = JepaWamPolicy.from_pretrained(checkpoint)
    preprocessor, postprocessor = make_pre_post_processors(policy.config, pretrained_path=checkpoint)
    env = MetaworldEnvConfig(task="reach-v3").create_envs(n_envs=1)["reach-v3"][0]
    obs, _ = env.reset(seed=[0])
    for _ in range(3):  # past the first action chunk
        batch = preprocess_observation(obs) | {"task": list(env.call("task_description"))}
        assert batch[OBS_IMAGE].shape == (1, 3, 480, 480)
        obs, *_ = env.step(postprocessor(policy.select_action(preprocessor(batch))).numpy())
    env.close()


@pytest.mark.slow
def test_quickstart_on_metaworld_smoke(tmp_path):
    """`jepawam-quickstart --env.type=metaworld --smoke` on one task: demos through LeRobot's env, cache, train, and
    both evaluations with the lerobot-eval flags results.json records."""
    out = tmp_path / "qs"
    log = _run([str(BIN / "jepawam-quickstart"), "--env.type=metaworld", "--smoke", f"--tasks={TASKS[1]}",
                "--eval_episodes=1", f"--output_dir={out}"], tmp_path, timeout=900)
    results = json.loads((out / "results.json").read_text())
    assert results["eval_env_flags"] == ["--env.type=jepawam_metaworld", "--env.image_size=128",
                                         "--env.shadow_size=0", "--eval.use_async_envs=true", f"--env.task={TASKS[1]}"]
    assert set(results["success_pc"]["trained"]) == set(results["success_pc"]["untrained"]) == {TASKS[1]}
    assert results["expert_success"] == {TASKS[1]: 1.0} and results["encoder"]["source"] == "random"
    saved = json.loads((out / "train" / "checkpoints" / "last" / "pretrained_model" / "config.json").read_text())
    assert saved["camera_keys"] == [OBS_IMAGE] and (saved["chunk_size"], saved["future_offset"]) == (16, 32)
    assert (out / "training_loss.png").stat().st_size > 0 and (out / f"rollout_{TASKS[1]}.mp4").is_file()
    for noise in ("Traceback", "Creating Meta-World", "Building vec env"):
        assert noise not in log, f"the quickstart's terminal shows {noise!r}"
