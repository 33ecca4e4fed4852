"""The seven LIBERO-Plus perturbations on the Fetch tasks, and `jepawam-robustness` end to end."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import assert_render_close, tiny_overrides

from lerobot_policy_jepawam.sim.config import JepaWamFetchEnvConfig
from lerobot_policy_jepawam.sim.fetch_env import FetchLanguageEnv, scene_class
from lerobot_policy_jepawam.sim.perturbations import PARAPHRASES, TRAINING_RANGE
from lerobot_policy_jepawam.sim.tasks import PERTURBATIONS, TASKS

ARTIFACTS = Path(__file__).parent / "artifacts"
VISUAL = ("camera", "robot", "light", "background", "noise", "layout")


def _reset(task="push", seed=3, size=48, **perturbation):
    env = FetchLanguageEnv(task, image_size=size, **perturbation)
    obs, info = env.reset(seed=seed)
    return env, obs, info


def _frames(obs) -> np.ndarray:
    return np.stack([obs["pixels"][cam] for cam in ("front", "side")])


def test_off_by_default_leaves_observations_as_they_were_before_perturbations_existed():
    sys.path.insert(0, str(ARTIFACTS))
    from make_fetch_unperturbed import DIGESTS, OUT, digest, observations

    recorded = dict(np.load(OUT))
    for task, expected in json.loads(DIGESTS.read_text())["digests"].items():
        assert digest(recorded, task) == expected, f"{OUT.name} is not what the digests recorded for {task}"
    current = observations()
    assert current.keys() == recorded.keys(), f"the env now observes other keys than {OUT.name} recorded"
    for key, ours in current.items():
        if ours.dtype == np.uint8:
            assert_render_close(ours, recorded[key], key)
        else:  # the simulator state and the instruction: only the rendering may round differently
            np.testing.assert_array_equal(ours, recorded[key], err_msg=key)
    cfg = JepaWamFetchEnvConfig()
    assert cfg.perturbation is None and cfg.gym_kwargs["perturbation"] is None
    env = FetchLanguageEnv(**cfg.gym_kwargs)
    assert env.perturbation is None and type(env.sim) is scene_class(cfg.task)  # gymnasium-robotics' own scene


@pytest.mark.parametrize("dimension", VISUAL)
def test_each_visual_perturbation_changes_the_frames_and_grows_with_its_level(dimension):
    _, reference, _ = _reset()
    diffs = []
    for level in (1, 3):
        env, obs, _ = _reset(perturbation=dimension, perturbation_level=level)
        assert not np.array_equal(_frames(obs), _frames(reference)), f"{dimension} {level} left the frames as they were"
        assert np.array_equal(env.render(), obs["pixels"]["front"])  # what rollout videos show
        diffs.append(np.abs(_frames(obs).astype(int) - _frames(reference)).mean())
        env.close()
    assert diffs[1] > diffs[0], f"{dimension}: level 3 changes less than level 1 ({diffs})"


def test_camera_moves_the_rendered_camera_pose():
    def pose(env):
        env.render()
        return env._renderers[env.current].scene.camera[0].pos.copy()  # where the frame was rendered from

    env, _, _ = _reset()
    plain = pose(env)
    env, _, _ = _reset(perturbation="camera", perturbation_level=2)
    assert env.camera_poses != env.default_camera_poses
    assert np.linalg.norm(pose(env) - plain) > 0.05  # metres


def test_robot_starts_the_gripper_displaced_without_touching_the_block():
    env, plain, _ = _reset()
    block, plain_mocap = env.privileged_state()["object"], env.sim.data.mocap_pos.copy()
    env, moved, _ = _reset(perturbation="robot", perturbation_level=3)
    shift = np.linalg.norm(moved["agent_pos"][:2] - plain["agent_pos"][:2])
    assert 0.04 < shift < 0.1 and moved["agent_pos"][2] > plain["agent_pos"][2]
    assert np.allclose(env.privileged_state()["object"], block, atol=1e-3)
    # Frame 0 without the mocap's guide lines, as unperturbed: only the displaced gripper tells them apart.
    assert np.array_equal(env.sim.data.mocap_pos, plain_mocap)
    gripper = moved["agent_pos"][:3].copy()
    env.step(np.zeros(env.action_space.shape, dtype=np.float32))
    assert np.linalg.norm(env.sim.data.mocap_pos[0] - gripper) < 0.03  # the first step snaps it onto the gripper


def test_language_gives_held_out_paraphrases_never_seen_in_demonstrations():
    demo_instructions = {task.instruction.lower() for task in TASKS.values()}  # what jepawam-demos records
    paraphrases = {p for levels in PARAPHRASES.values() for level in levels for p in level}
    assert len(paraphrases) == 3 * 3 * len(TASKS)
    assert not {p.lower().strip(" .") for p in paraphrases} & demo_instructions
    for task in TASKS:
        for level in (1, 2, 3):
            env = FetchLanguageEnv(task, image_size=16, perturbation="language", perturbation_level=level)
            drawn = {env.reset(seed=seed)[1]["task"] for seed in range(8)}
            assert env.task == env.task_description and drawn == set(PARAPHRASES[task][level - 1])
            env.close()


@pytest.mark.parametrize("task", ["reach", "push", "pick_place"])
def test_layout_spawns_outside_the_training_range_with_a_distractor(task):
    for level in (1, 3):
        env, _, _ = _reset(task, perturbation="layout", perturbation_level=level)
        state, centre = env.privileged_state(), env.sim.initial_gripper_xpos[:2]
        placed = [state["goal"][:2]] + ([state["object"][:2]] if "object" in state else [])
        for xy in placed:
            offset = np.abs(xy - centre).max()
            assert TRAINING_RANGE + 0.04 * (level - 1) < offset <= TRAINING_RANGE + 0.04 * level + 1e-9
        distractor = env.sim.data.body("distractor0").xpos  # on the table, inside the range, clear of both
        assert abs(distractor[2] - 0.425) < 0.01 and np.abs(distractor[:2] - centre).max() <= TRAINING_RANGE
        assert all(np.linalg.norm(distractor[:2] - xy) > 0.07 for xy in placed)


@pytest.mark.parametrize("dimension", PERTURBATIONS)
def test_deterministic_per_seed_and_different_across_seeds(dimension):
    perturbed = FetchLanguageEnv("push", image_size=32, perturbation=dimension, perturbation_level=2)
    plain = FetchLanguageEnv("push", image_size=32)

    def delta(seed):  # what the perturbation adds to this seed's episode (the seed also draws goal and block)
        obs, info = perturbed.reset(seed=seed)
        reference, _ = plain.reset(seed=seed)
        return (_frames(obs).astype(int) - _frames(reference)).tobytes() + (obs["agent_pos"] - reference["agent_pos"]
                                                                           ).tobytes() + info["task"].encode()

    first = delta(5)
    draws = [delta(seed) for seed in range(6, 12)]
    assert delta(5) == first  # same seed, same perturbation, also after other episodes on the same env
    assert len(set(draws)) > 1


def test_env_config_rejects_bad_perturbations():
    cfg = JepaWamFetchEnvConfig(task="reach", perturbation="light", perturbation_level=2)
    assert cfg.gym_kwargs["perturbation"] == "light" and cfg.gym_kwargs["perturbation_level"] == 2
    with pytest.raises(ValueError, match="env.perturbation"):
        JepaWamFetchEnvConfig(perturbation="fog")
    with pytest.raises(ValueError, match="env.perturbation_level"):
        JepaWamFetchEnvConfig(perturbation="light", perturbation_level=4)
    with pytest.raises(ValueError, match="needs `env.perturbation`"):
        JepaWamFetchEnvConfig(perturbation_level=2)


def test_robustness_config_names_the_bad_flag():
    from lerobot_policy_jepawam.cli.robustness import RobustnessConfig

    with pytest.raises(ValueError, match="--dimensions"):
        RobustnessConfig(dimensions="camera,fog")
    with pytest.raises(ValueError, match="--levels"):
        RobustnessConfig(levels="1,5")
    with pytest.raises(ValueError, match="set by the sweep"):
        RobustnessConfig(env=JepaWamFetchEnvConfig(perturbation="light"))
    with pytest.raises(ValueError, match="--policy.path"):
        RobustnessConfig()


@pytest.fixture
def fetch_checkpoint(backbones, tmp_path) -> Path:
    """An untrained tiny JEPA-WAM saved for the Fetch env's features, as lerobot-train saves one."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.utils.constants import ACTION, OBS_STATE

    from lerobot_policy_jepawam.policies.jepa_wam.configuration_jepawam import JepaWamConfig
    from lerobot_policy_jepawam.policies.jepa_wam.modeling_jepawam import JepaWamPolicy
    from lerobot_policy_jepawam.policies.jepa_wam.processor_jepawam import make_jepa_wam_pre_post_processors

    cameras = ["observation.images.front", "observation.images.side"]
    config = JepaWamConfig(**tiny_overrides(backbones), camera_keys=cameras, device="cpu", push_to_hub=False,
                           input_features={**{c: PolicyFeature(FeatureType.VISUAL, (3, 32, 32)) for c in cameras},
                                           OBS_STATE: PolicyFeature(FeatureType.STATE, (10,))},
                           output_features={ACTION: PolicyFeature(FeatureType.ACTION, (4,))})
    stats = {key: {"q01": -torch.ones(dim), "q99": torch.ones(dim)} for key, dim in ((OBS_STATE, 10), (ACTION, 4))}
    path = tmp_path / "pretrained_model"
    JepaWamPolicy(config).save_pretrained(path)
    for pipeline in make_jepa_wam_pre_post_processors(config, stats):
        pipeline.save_pretrained(path)
    return path


@pytest.mark.slow
def test_jepawam_robustness_writes_table_chart_and_grid(fetch_checkpoint, tmp_path, monkeypatch):
    from lerobot_policy_jepawam.cli import robustness

    out = tmp_path / "robustness"
    monkeypatch.setattr(sys, "argv", [
        "jepawam-robustness", f"--policy.path={fetch_checkpoint}", "--policy.device=cpu", "--env.type=jepawam_fetch",
        "--env.task=reach,push",
        "--env.image_size=32", "--env.episode_length=3", "--eval.n_episodes=1", "--eval.batch_size=1",
        "--dimensions=camera,language", "--levels=1,3", f"--output_dir={out}"])
    robustness.main()
    summary = json.loads((out / "robustness.json").read_text())
    cells = {(c["dimension"], c["level"], c["task"]) for c in summary["cells"]}
    assert cells == {(d, lvl, t) for d, lvl in [("none", 0), ("camera", 1), ("camera", 3), ("language", 1),
                                                ("language", 3)] for t in ("reach", "push")}
    assert all(c["n_episodes"] == 1 and c["pc_success"] in (0.0, 100.0) for c in summary["cells"])
    table = (out / "robustness.md").read_text()
    assert "| Task | Level | ID | Cam. | Rob. | Lang. | Lit. | Back. | Noi. | Lay. | Avg. |" in table
    assert table.count("| reach |") == 3 and "| all tasks | all |" in table  # levels 1, 3, all
    for png in ("robustness.png", "perturbations.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert list((out / "videos" / "camera_3").rglob("*.mp4"))
    monkeypatch.setattr(sys, "argv", ["jepawam-robustness", "--env.type=pusht", f"--policy.path={fetch_checkpoint}"])
    with pytest.raises(SystemExit, match="only on --env.type=jepawam_fetch"):
        robustness.main()
