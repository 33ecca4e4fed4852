"""The embedded Fetch language tasks: env contract, scripted experts, dataset writer, LeRobot registration."""

import numpy as np
import pytest

from lerobot_policy_jepawam.sim.config import JepaWamFetchEnvConfig
from lerobot_policy_jepawam.sim.fetch_env import FetchLanguageEnv
from lerobot_policy_jepawam.sim.tasks import (
    ACTION_DIM,
    ACTION_NAMES,
    CAMERA_NAMES,
    EPISODE_LENGTH,
    FPS,
    STATE_DIM,
    TASK_NAMES,
    TASKS,
    expert_action,
)


@pytest.mark.parametrize("task", TASK_NAMES)
def test_reset_step_render_shapes_and_camera_order(task):
    env = FetchLanguageEnv(task, image_size=64)
    obs, info = env.reset(seed=0)
    assert list(obs["pixels"]) == list(CAMERA_NAMES) == ["front", "side"]
    assert all(img.shape == (64, 64, 3) and img.dtype == np.uint8 for img in obs["pixels"].values())
    assert obs["agent_pos"].shape == (STATE_DIM,) and "is_success" in info
    assert not np.array_equal(obs["pixels"]["front"], obs["pixels"]["side"])  # two distinct views
    obs2, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert obs2["agent_pos"].shape == (STATE_DIM,) and isinstance(info["is_success"], bool)
    assert env.render().shape == (64, 64, 3)
    assert env.task == env.task_description == TASKS[task].instruction and env._max_episode_steps == 50
    env.close()


@pytest.mark.parametrize("task", ["reach", "push"])
def test_privileged_state_appends_the_true_block_and_target_positions(task):
    env = FetchLanguageEnv(task, image_size=16, privileged_state=True)
    obs, _ = env.reset(seed=0)
    obs, *_ = env.step(env.action_space.sample())
    truth = env.privileged_state()
    state = obs["agent_pos"]
    assert state.shape == (STATE_DIM + 6,) and env.observation_space["agent_pos"].shape == state.shape
    assert np.allclose(state[-3:], truth["goal"]) and np.allclose(state[-6:-3], truth.get("object", np.zeros(3)))
    cfg = JepaWamFetchEnvConfig(task=task, privileged_state=True)
    assert cfg.features["agent_pos"].shape == (STATE_DIM + 6,) and cfg.gym_kwargs["privileged_state"]
    env.close()


def test_each_task_has_its_own_instruction_and_all_mixes_them():
    assert len({task.instruction for task in TASKS.values()}) == len(TASKS)
    env = FetchLanguageEnv("all", image_size=32)
    seen = {env.reset(seed=s)[1]["task"] for s in range(12)}
    assert seen == {task.instruction for task in TASKS.values()}


def test_the_goal_is_only_in_the_images():
    env = FetchLanguageEnv("reach", image_size=64)
    a, _ = env.reset(seed=1)
    b, _ = env.reset(seed=2)
    assert np.allclose(a["agent_pos"], b["agent_pos"])  # same start pose, different goals
    assert not np.array_equal(a["pixels"]["front"], b["pixels"]["front"])


@pytest.mark.parametrize("task", TASK_NAMES)
def test_expert_solves_its_task_on_fixed_seeds(task):
    env = FetchLanguageEnv(task, image_size=16)
    solved = 0
    for seed in range(20):
        env.reset(seed=seed)
        for _ in range(env._max_episode_steps):
            _, _, success, truncated, _ = env.step(expert_action(env.privileged_state()))
            if success or truncated:
                break
        solved += success
    assert solved >= 19, f"{task}: {solved}/20"


def test_the_env_its_config_and_the_demos_share_the_fetch_arms_rate_and_action():
    """One FPS, episode length and action layout (sim/tasks.py), and FPS is the simulator's: one action per 20
    MuJoCo substeps of 2 ms."""
    from lerobot_policy_jepawam.sim.demos import dataset_features

    env = FetchLanguageEnv("reach", image_size=16)
    cfg = JepaWamFetchEnvConfig()
    assert env.sim.dt == pytest.approx(1 / FPS) and env.metadata["render_fps"] == cfg.fps == FPS == 25
    assert env._max_episode_steps == cfg.episode_length == EPISODE_LENGTH
    assert env.action_space.shape == cfg.features["action"].shape == dataset_features(16, False)["action"]["shape"]
    assert env.action_space.shape == (ACTION_DIM,) == (len(ACTION_NAMES),) == (4,)
    env.close()


def test_env_config_builds_vector_envs_per_task():
    cfg = JepaWamFetchEnvConfig(task="reach,push", image_size=32)
    envs = cfg.create_envs(n_envs=2, use_async_envs=False)
    assert list(envs) == ["reach", "push"]
    vec = envs["push"][0]
    obs, _ = vec.reset(seed=0)
    assert obs["pixels"]["front"].shape == (2, 32, 32, 3)
    assert list(vec.call("task_description")) == [TASKS["push"].instruction] * 2
    assert cfg.features_map["pixels/side"] == "observation.images.side"
    with pytest.raises(ValueError, match="env.task"):
        JepaWamFetchEnvConfig(task="fly")


def test_demos_write_a_lerobot_dataset_with_future_frames(tmp_path):
    import torch
    from helpers import assert_global_quantiles
    from lerobot.datasets.io_utils import load_stats
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_policy_jepawam.sim.demos import record

    rates = record({"reach": 3, "push": 2}, "local/fetch", tmp_path / "data", image_size=32, video=True)
    assert rates["reach"] == 1.0
    assert_global_quantiles(load_stats(tmp_path / "data"), tmp_path / "data")  # meta/stats.json: all frames
    ds = LeRobotDataset("local/fetch", root=tmp_path / "data",
                        delta_timestamps={"observation.images.front": [0, 8 / 25], "action": [0, 1 / 25]})
    assert ds.meta.total_episodes == 3 + round(2 * rates["push"])
    assert set(ds.meta.tasks.index) == {TASKS["reach"].instruction, TASKS["push"].instruction}
    last = ds.meta.episodes["dataset_to_index"][0] - 1  # last frame of the first episode
    item = ds[int(last)]
    assert item["observation.images.front"].shape == (2, 3, 32, 32)
    assert torch.equal(item["observation.images.front"][0], item["observation.images.front"][1])  # clamped
    with pytest.raises(FileExistsError, match="--overwrite"):
        record({"reach": 1}, "local/fetch", tmp_path / "data", image_size=32)


def test_demo_counts_are_one_for_all_tasks_or_one_per_task():
    from lerobot_policy_jepawam.sim.demos import episodes_per_task

    assert episodes_per_task(["reach", "push"], "5") == {"reach": 5, "push": 5}
    assert episodes_per_task(["reach", "push"], "600, 100") == {"reach": 600, "push": 100}
    for bad in ("1,2,3", "0", "-1", "ten", "5,"):
        with pytest.raises(ValueError, match="`num_episodes`"):
            episodes_per_task(["reach", "push"], bad)


def test_demos_cli_takes_the_flags_as_readme_types_them(capsys):
    from lerobot_policy_jepawam.cli.common import parse
    from lerobot_policy_jepawam.cli.demos import DemosConfig, cli_args

    cfg = parse(DemosConfig, cli_args(["--env.task=push", "--num_episodes=300", "--env.image_size=96", "--no-video",
                                       "--env.privileged_state", "--seed=1", "--overwrite", "--root=push"]))
    assert isinstance(cfg.env, JepaWamFetchEnvConfig) and cfg.episodes == {"push": 300} and cfg.env.image_size == 96
    assert cfg.video is False and cfg.env.privileged_state and cfg.overwrite and cfg.seed == 1
    for bad, named in [(["--root=x", "--env.taks=push"], "--env.taks"), (["--root=x", "--env.task=fly"], "env.task"),
                       (["--env.task=push"], "--root"), (["--root=x", "--num_episodes=1,2"], "num_episodes")]:
        with pytest.raises(SystemExit) as exit_info:
            parse(DemosConfig, cli_args(bad))
        message = exit_info.value.code if isinstance(exit_info.value.code, str) else ""  # what the terminal shows
        error = (capsys.readouterr().err + message).strip().splitlines()
        assert len(error) == 1 and named in error[0], error


def test_jepawam_demos_is_the_cli_module():
    from importlib.metadata import entry_points

    (script,) = entry_points(group="console_scripts", name="jepawam-demos")
    assert script.value == "lerobot_policy_jepawam.cli.demos:main"
