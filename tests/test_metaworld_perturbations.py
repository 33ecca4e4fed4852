"""LIBERO-Plus's seven dimensions on LeRobot's MetaWorld env (sim/metaworld_perturbations.py): each changes the frame
(the instruction, for language), more at level 5 than at level 1, the same way at the same seed. They sit on top of
LeRobot's own env, whose physics, success check and unperturbed frames stay LeRobot's."""

import cv2
import mujoco
import numpy as np
import pytest
from lerobot.envs.metaworld import TASK_DESCRIPTIONS, MetaworldEnv

from lerobot_policy_jepawam.sim import metaworld_perturbations as perturbations
from lerobot_policy_jepawam.sim.metaworld import METAWORLD_LEVELS, JepaWamMetaworldEnvConfig
from lerobot_policy_jepawam.sim.metaworld_demos import ExpertView
from lerobot_policy_jepawam.sim.metaworld_perturbations import (
    CAMERA_BANDS,
    DISTRACTORS,
    LAYOUT_BAND,
    NOISE,
    PARAPHRASES,
    ROBOT_BAND,
    first_frame,
)
from lerobot_policy_jepawam.sim.tasks import PERTURBATIONS

TASK = "reach-v3"  # the experts' quickest task (44 steps on average)
SIZE = 48
SEEDS = (1, 2)


def _config(dimension=None, level=1, task=TASK) -> JepaWamMetaworldEnvConfig:
    return JepaWamMetaworldEnvConfig(task=task, image_size=SIZE, perturbation=dimension, perturbation_level=level)


def _env(dimension=None, level=1, env_class=MetaworldEnv):
    """LeRobot's env (or a subclass) as the config's `create_envs` builds each of its envs."""
    cfg = _config(dimension, level)
    return cfg.build(env_class(task=TASK, **cfg.gym_kwargs))


def _first_frames(dimension, level, seeds=SEEDS) -> list[tuple[np.ndarray, str]]:
    """(frame, instruction) after a reset at each seed, then at the first seed again, all on one env. Its scene
    stays MetaWorld's last draw at every seed, so that only the perturbation's own draw can tell seeds apart."""
    env = _env(dimension, level)
    env.unwrapped._env._freeze_rand_vec = True
    out = []
    for seed in (*seeds, seeds[0]):
        obs, _ = env.reset(seed=seed)
        assert np.array_equal(env.render(), obs["pixels"])  # what rollout videos show
        out.append((obs["pixels"].copy(), env.get_wrapper_attr("task_description")))
    env.close()
    return out


@pytest.fixture(scope="module")
def unperturbed() -> list[tuple[np.ndarray, str]]:
    frames = _first_frames(None, 1)
    assert all(np.array_equal(frame, frames[0][0]) for frame, _ in frames)  # one scene at every seed
    return frames


def _change(frames, reference) -> float:
    return float(np.mean([np.abs(frame.astype(int) - reference).mean() for frame, _ in frames]))


@pytest.mark.parametrize("dimension", PERTURBATIONS)
def test_each_dimension_perturbs_per_seed_and_more_at_level_5(dimension, unperturbed):
    plain, instruction = unperturbed[0]
    seeds = tuple(range(1, 7)) if dimension == "language" else SEEDS  # enough draws to meet both paraphrases
    by_level = {level: _first_frames(dimension, level, seeds) for level in (1, 5)}
    for level, frames in by_level.items():
        (first, first_text), *others, (again, again_text) = frames
        assert np.array_equal(first, again) and first_text == again_text  # the same seed, after other episodes
        if dimension == "language":
            assert all(np.array_equal(frame, plain) for frame, _ in frames)
            assert {text for _, text in frames} == set(PARAPHRASES[TASK][level - 1])
        else:
            assert {text for _, text in frames} == {instruction}
            assert not any(np.array_equal(frame, plain) for frame, _ in frames), f"{dimension} {level}: unchanged"
            assert not np.array_equal(first, others[0][0])  # another seed, another draw
    if dimension != "language":
        low, high = (_change(by_level[level][:-1], plain) for level in (1, 5))
        assert high > low > 0, f"{dimension}: level 5 changes the frame less than level 1 ({high} vs {low})"


def test_unset_is_lerobots_own_env_and_first_frame_builds_through_the_config():
    cfg = _config()
    env = MetaworldEnv(task=TASK, **cfg.gym_kwargs)
    assert cfg.build(env) is env  # not wrapped
    plain = env.reset(seed=3)[0]["pixels"]
    env.close()
    vector = cfg.create_envs(n_envs=1)[TASK][0]
    assert type(vector.envs[0]) is MetaworldEnv
    assert np.array_equal(vector.reset(seed=[3])[0]["pixels"][0], plain)
    vector.close()
    frame, text = first_frame(cfg, TASK, 3)
    assert np.array_equal(frame, plain) and text == TASK_DESCRIPTIONS[TASK]
    frame, text = first_frame(_config("language", 3), TASK, 3)
    assert np.array_equal(frame, plain) and text in PARAPHRASES[TASK][2]


def _expert_episode(dimension, seed=5) -> tuple[list[np.ndarray], int, bool]:
    """MetaWorld's expert through the env: the raw observations, the steps until the episode ended, success."""
    env = _env(dimension, 3 if dimension else 1, ExpertView)
    env.reset(seed=seed)
    expert = env.unwrapped
    states = [expert.raw_obs.copy()]
    for step in range(1, expert._max_episode_steps + 1):
        action = np.clip(expert.expert_policy.get_action(expert.raw_obs), -1.0, 1.0).astype(np.float32)
        _, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
        states.append(expert.raw_obs.copy())
    env.close()
    return states, step, info["is_success"]


def test_the_physics_and_success_stay_lerobots():
    """The expert solves the task under every dimension that leaves the scene's objects where they were, at the
    step and through the states it does unperturbed: background's recompiled model is MetaWorld's physics."""
    states, steps, success = _expert_episode(None)
    assert success and steps < 500
    for dimension in ("camera", "light", "background", "noise", "language"):
        perturbed, perturbed_steps, perturbed_success = _expert_episode(dimension)
        assert perturbed_success and perturbed_steps == steps, dimension
        assert all(np.array_equal(a, b) for a, b in zip(perturbed, states, strict=True)), dimension


def test_layout_draws_beyond_metaworlds_box_with_distractors_on_the_table():
    """Positions at a Chebyshev distance in the level's band beyond MetaWorld's box; the level's distractors on the
    table, clear of the object and the goal, the others hidden."""
    for level in (1, 5):
        env = _env("layout", level)
        env.reset(seed=4)
        mw = env.unwrapped._env
        low, high = mw._random_reset_space.low, mw._random_reset_space.high
        axes = (np.arange(low.size) % 3 < 2) & (high > low)
        vec = mw._last_rand_vec
        distance = np.maximum(low - vec, vec - high)[axes].max()
        floor = LAYOUT_BAND[level - 2] if level > 1 else LAYOUT_BAND[0] / 2
        assert floor < distance <= LAYOUT_BAND[level - 1] + 1e-12
        assert np.allclose(mw.data.body("obj").xpos, vec[:3]) and np.allclose(mw._target_pos, vec[3:])  # placed
        shown = [mw.model.geom(f"distractor{i}") for i in range(3) if mw.model.geom(f"distractor{i}").group[0] == 0]
        assert len(shown) == DISTRACTORS[level - 1]
        for geom in shown:  # standing on the table, colliding with nothing
            position = mw.data.geom(geom.id).xpos
            assert position[2] == pytest.approx(geom.size[0]) and geom.contype[0] == geom.conaffinity[0] == 0
            assert min(np.linalg.norm(position[:2] - vec[:2]), np.linalg.norm(position[:2] - vec[3:5])) > 0.1
        env.close()


def test_the_recompiled_model_is_metaworlds_plus_what_it_adds():
    """Background's textures and layout's distractors come last: every array of the model MetaWorld built (with
    LeRobot's camera and the last reset's object poses) is the recompiled model's leading rows, names aside."""
    def model(dimension):
        cfg = _config(dimension, 1, "drawer-open-v3")
        env = cfg.build(MetaworldEnv(task="drawer-open-v3", **cfg.gym_kwargs))
        env.close()
        return env.unwrapped._env.model

    built = model(None)
    for dimension, added in (("background", {"ntex": 8, "nmat": 8}), ("layout", {"nbody": 3, "ngeom": 3})):
        recompiled = model(dimension)
        assert {n: getattr(recompiled, n) - getattr(built, n) for n in ("nq", "nv", "nbody", "ngeom", "ntex", "nmat")} \
            == {"nq": 0, "nv": 0, "nbody": 0, "ngeom": 0, "ntex": 0, "nmat": 0} | added
        for name in dir(built):
            ours = getattr(built, name)
            if isinstance(ours, np.ndarray) and ours.ndim and not name.startswith(("name", "_")):
                assert np.array_equal(ours, getattr(recompiled, name)[: len(ours)], equal_nan=True), (dimension, name)


def test_layout_distractors_change_no_physics(monkeypatch):
    """MetaWorld's expert on the model with the distractors and on LeRobot's own env handed the same positions:
    bit-identical states. On drawer-open, whose reset moves the drawer's body: MetaWorld settles the hand before it
    places the objects, so a reset starts from the model's last object poses, which the recompiled model keeps."""
    drawn = []
    beyond = perturbations._beyond_the_box
    monkeypatch.setattr(perturbations, "_beyond_the_box", lambda *args: drawn.append(beyond(*args)) or drawn[-1])
    cfg = _config("layout", 5, "drawer-open-v3")
    env = cfg.build(ExpertView(task="drawer-open-v3", **cfg.gym_kwargs))
    env.reset(seed=4)
    cfg = _config(task="drawer-open-v3")
    plain = cfg.build(ExpertView(task="drawer-open-v3", **cfg.gym_kwargs))
    replay = iter(list(drawn))  # MetaWorld's reset draws twice, and more while objects are too close
    plain._env._get_state_rand_vec = lambda: next(replay)
    plain.reset(seed=4)
    del plain._env._get_state_rand_vec
    expert, mw = env.unwrapped, env.unwrapped._env
    assert plain._env.model.nq == mw.model.nq and plain._env.model.nbody == mw.model.nbody - 3
    assert np.array_equal(plain.raw_obs, expert.raw_obs)
    for _ in range(30):
        action = np.clip(expert.expert_policy.get_action(expert.raw_obs), -1.0, 1.0).astype(np.float32)
        _, reward, terminated, _, info = env.step(action)
        _, plain_reward, _, _, plain_info = plain.step(action)
        assert plain_reward == reward and plain_info["is_success"] == info["is_success"]
        if terminated:  # LeRobot's env has reset itself
            break
        assert np.array_equal(mw.data.qpos, plain._env.data.qpos) and np.array_equal(mw.data.qvel, plain._env.data.qvel)
    env.close()
    plain.close()


def test_camera_turns_about_the_point_it_looks_at():
    def view(model, camera):
        """Where its optical axis meets the table, and its azimuth, elevation (degrees) and distance from there."""
        frame = np.zeros(9)
        mujoco.mju_quat2Mat(frame, model.cam_quat[camera])
        position, forward = model.cam_pos[camera].copy(), -frame.reshape(3, 3)[:, 2]
        target = position - forward * position[2] / forward[2]
        offset = position - target
        return target, np.degrees(np.arctan2(offset[1], offset[0])), np.degrees(
            np.arcsin(offset[2] / np.linalg.norm(offset))), np.linalg.norm(offset)

    env = _env("camera", 5)
    mw = env.unwrapped._env
    camera = mw.mujoco_renderer.camera_id
    assert np.allclose(mw.model.cam_pos[camera], [0.75, 0.075, 0.7])  # LeRobot's corner2
    target, azimuth, elevation, distance = view(mw.model, camera)
    for seed in SEEDS:
        env.reset(seed=seed)
        moved_target, moved_azimuth, moved_elevation, moved_distance = view(mw.model, camera)
        assert np.allclose(moved_target, target, atol=1e-9)  # still aimed at the point it looked at
        for change, key in ((moved_azimuth - azimuth, "azimuth"), (moved_elevation - elevation, "elevation"),
                            (moved_distance / distance - 1, "distance")):
            assert CAMERA_BANDS[key][3] < abs(change) <= CAMERA_BANDS[key][4] + 1e-9, (key, change)
    env.close()


def test_robot_starts_the_hand_displaced_inside_metaworlds_bounds():
    env = _env("robot", 5)
    mw = env.unwrapped._env
    default = np.array(mw.hand_init_pos)
    starts = []
    for seed in SEEDS:
        obs, _ = env.reset(seed=seed)
        offset = np.linalg.norm(mw.hand_init_pos - default)  # from MetaWorld's own start, not the last episode's
        assert ROBOT_BAND[3] < offset <= ROBOT_BAND[4] + 1e-12
        assert np.all((mw.hand_init_pos >= mw.mocap_low) & (mw.hand_init_pos <= mw.mocap_high))
        starts.append((mw.hand_init_pos.copy(), obs["agent_pos"][:3].copy()))
    (target, hand), (other_target, other_hand) = starts
    assert np.linalg.norm((hand - other_hand) - (target - other_target)) < 0.01  # the reset moved the hand there
    env.close()


def test_each_corruption_grows_with_its_severity_at_any_frame_size(unperturbed):
    frame = unperturbed[0][0]
    for name in NOISE:
        def corrupt(severity, image=frame, step=0, name=name):
            return perturbations._corruption(name, severity, np.random.default_rng(0), 7, image.shape[0])(image, step)

        changes = [np.abs(corrupt(severity).astype(int) - frame).mean() for severity in (1.0, 5.0)]
        assert changes[1] > changes[0] > 0, (name, changes)
        assert np.array_equal(corrupt(3.0), corrupt(3.0))
        assert np.array_equal(corrupt(3.0, step=1), corrupt(3.0, step=0)) == (name != "gaussian_noise")
    # Pixel-sized parameters follow the frame: motion blur of the frame at 4x its size, shrunk, is the same blur
    # (with the streak's length in pixels fixed instead, the gap is 0.7 of the change).
    def shrunk(image):
        return cv2.resize(image, (SIZE, SIZE), interpolation=cv2.INTER_AREA).astype(int)

    big = cv2.resize(frame, (4 * SIZE, 4 * SIZE), interpolation=cv2.INTER_CUBIC)
    small = perturbations._corruption("motion_blur", 4.0, np.random.default_rng(0), 7, SIZE)(frame, 0)
    large = perturbations._corruption("motion_blur", 4.0, np.random.default_rng(0), 7, 4 * SIZE)(big, 0)
    change, gap = np.abs(small.astype(int) - shrunk(big)).mean(), np.abs(small.astype(int) - shrunk(large)).mean()
    assert gap < 0.4 * change, (gap, change)


def _through_make_env(dimension) -> tuple[np.ndarray, str]:
    """The first frame and instruction of a vector env from LeRobot's `make_env`, as lerobot-eval reads them. (An env
    is freed before the next is made: freeing a MuJoCo renderer frees GL objects of whichever context is current.)"""
    from lerobot.envs.factory import make_env

    vector = make_env(_config(dimension, 3), n_envs=1)[TASK][0]
    obs, _ = vector.reset(seed=[0])
    (text,) = vector.call("task_description")
    assert vector.call("_max_episode_steps") == (500,)  # LeRobot's cap, read through the wrapper
    vector.close()
    return obs["pixels"][0], text


def test_lerobots_make_env_builds_the_perturbed_vector_env():
    plain = first_frame(_config(), TASK, 0)[0]
    frame, text = _through_make_env("light")
    assert text == TASK_DESCRIPTIONS[TASK] and not np.array_equal(frame, plain)
    frame, text = _through_make_env("language")
    assert text in PARAPHRASES[TASK][2] and np.array_equal(frame, plain)


def test_paraphrases_cover_every_task_at_every_level_and_none_is_lerobots():
    assert set(PARAPHRASES) == set(TASK_DESCRIPTIONS)
    for task, levels in PARAPHRASES.items():
        assert len(levels) == len(METAWORLD_LEVELS) and all(len(level) == 2 for level in levels), task
        texts = [text for level in levels for text in level]
        assert len(set(texts)) == 10 and all(isinstance(text, str) and text.strip() for text in texts), task
        assert TASK_DESCRIPTIONS[task].lower() not in {text.lower().strip(" .") for text in texts}, task
    words = [np.mean([len(text.split()) for levels in PARAPHRASES.values() for text in levels[i]]) for i in range(5)]
    assert words == sorted(words) and words[4] > 2 * words[0]  # graded: synonyms ... wordy rewrites


def test_bad_perturbations_are_refused_naming_the_key():
    from dataclasses import dataclass

    import draccus
    from lerobot.envs.configs import EnvConfig

    @dataclass
    class Eval:
        env: EnvConfig

    with pytest.raises(ValueError, match=r"unknown `env.perturbation` 'lighting': choose from \('camera'"):
        _config("lighting")
    for level in (0, 6):
        with pytest.raises(ValueError, match=r"`env.perturbation_level` must be one of \(1, 2, 3, 4, 5\)"):
            _config("light", level)
    with pytest.raises(ValueError, match="`env.perturbation_level` needs `env.perturbation`"):
        _config(None, 2)
    cfg = draccus.parse(Eval, args=["--env.type=jepawam_metaworld", "--env.task=reach-v3",
                                    "--env.perturbation=noise", "--env.perturbation_level=5"]).env
    assert (cfg.perturbation, cfg.perturbation_level) == ("noise", 5)
