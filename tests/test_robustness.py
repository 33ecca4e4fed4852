"""The seven LIBERO-Plus perturbations on the Fetch tasks, and `jepawam-robustness` end to end."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import assert_render_close, tiny_overrides

from lerobot_policy_jepawam.cli.significance import mcnemar, wilson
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
    for shard in ("0/2", "3/2", "2", "1/0", "a/b"):
        with pytest.raises(ValueError, match="`--shard`.*1 <= K <= N, 1-based"):
            RobustnessConfig(shard=shard, policy=_policy())
    with pytest.raises(ValueError, match="drop --shard"):
        RobustnessConfig(merge=True, shard="1/2")
    assert RobustnessConfig(merge=True).policy is None  # a merge reads records only


def test_robustness_runs_on_metaworld_at_its_own_levels():
    from lerobot.envs.configs import PushtEnv

    from lerobot_policy_jepawam.cli.common import parse
    from lerobot_policy_jepawam.cli.robustness import RobustnessConfig, with_env_type
    from lerobot_policy_jepawam.sim.metaworld import JepaWamMetaworldEnvConfig

    env = JepaWamMetaworldEnvConfig(task="door-open-v3,drawer-close-v3")
    cfg = RobustnessConfig(env=env, policy=_policy(), dimensions="light")
    assert cfg.level_list == [1, 2, 3, 4, 5]  # MetaWorld's own, by default all of them
    assert [(c.task, c.name) for c in cfg.cells] == [(t, n) for t in ("door-open-v3", "drawer-close-v3") for n in
                                                     ("in_distribution", "light_1", "light_2", "light_3", "light_4",
                                                      "light_5")]
    assert RobustnessConfig(env=env, policy=_policy(), levels="5").level_list == [5]
    with pytest.raises(ValueError, match="--levels.*jepawam_fetch's levels"):
        RobustnessConfig(policy=_policy(), levels="5")
    with pytest.raises(ValueError, match="unknown `env.task` 'reach'"):
        RobustnessConfig(env=JepaWamMetaworldEnvConfig(task="reach"), policy=_policy())
    with pytest.raises(ValueError, match="--env.type=pusht: the perturbations exist only on --env.type=jepawam_fetch "
                                         "and --env.type=jepawam_metaworld"):
        RobustnessConfig(env=PushtEnv(), policy=_policy())
    # Without --env.type the command line means Fetch, as before there was a choice.
    parsed = parse(RobustnessConfig, with_env_type(["--env.task=push", "--merge=true", "--output_dir=x"]))
    assert type(parsed.env) is JepaWamFetchEnvConfig and parsed.env.task == "push"


def _tiny_checkpoint(backbones, path: Path, cameras: list[str], state_dim: int, **overrides) -> Path:
    """An untrained tiny JEPA-WAM saved for an env's features, as lerobot-train saves one."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.utils.constants import ACTION, OBS_STATE

    from lerobot_policy_jepawam.policies.jepa_wam.configuration_jepawam import JepaWamConfig
    from lerobot_policy_jepawam.policies.jepa_wam.modeling_jepawam import JepaWamPolicy
    from lerobot_policy_jepawam.policies.jepa_wam.processor_jepawam import make_jepa_wam_pre_post_processors

    config = JepaWamConfig(**tiny_overrides(backbones) | overrides, camera_keys=cameras, device="cpu",
                           push_to_hub=False,
                           input_features={**{c: PolicyFeature(FeatureType.VISUAL, (3, 32, 32)) for c in cameras},
                                           OBS_STATE: PolicyFeature(FeatureType.STATE, (state_dim,))},
                           output_features={ACTION: PolicyFeature(FeatureType.ACTION, (4,))})
    stats = {key: {"q01": -torch.ones(dim), "q99": torch.ones(dim)} for key, dim in ((OBS_STATE, state_dim),
                                                                                    (ACTION, 4))}
    JepaWamPolicy(config).save_pretrained(path)
    for pipeline in make_jepa_wam_pre_post_processors(config, stats):
        pipeline.save_pretrained(path)
    return path


@pytest.fixture
def fetch_checkpoint(backbones, tmp_path) -> Path:
    return _tiny_checkpoint(backbones, tmp_path / "pretrained_model",
                            ["observation.images.front", "observation.images.side"], 10)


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


# --- cells, shards, records, merge ---------------------------------------------------------------------------------


def _policy(path="checkpoints/act"):
    """Any LeRobot policy's config: nothing but the checkpoint's name and type reaches the records."""
    from lerobot.policies.act.configuration_act import ACTConfig

    config = ACTConfig(device="cpu", push_to_hub=False)
    config.pretrained_path = Path(path)
    return config


def _config(out, shard=None, seed=1000, n_episodes=6, image_size=16, policy="checkpoints/act"):
    from lerobot.configs.default import EvalConfig

    from lerobot_policy_jepawam.cli.robustness import RobustnessConfig

    return RobustnessConfig(env=JepaWamFetchEnvConfig(task="reach,push", image_size=image_size),
                            policy=_policy(policy), output_dir=out, dimensions="camera,light,layout", levels="1,3",
                            shard=shard, seed=seed, eval=EvalConfig(n_episodes=n_episodes, batch_size=1))


@pytest.fixture
def evaluations(monkeypatch) -> list:
    """LeRobot's evaluation of a cell replaced by a draw seeded by the cell: the cells evaluated, in order."""
    import zlib

    from lerobot_policy_jepawam.cli import robustness

    calls = []

    def evaluate_cell(cfg, loaded, cell):
        assert loaded == "policy"
        calls.append(cell)
        rng = np.random.default_rng(zlib.crc32(repr(cell).encode()))
        successes = rng.random(cfg.eval.n_episodes) < (0.9 if cell.level == 0 else 0.3)
        return {"successes": [bool(s) for s in successes], "video_paths": []}

    monkeypatch.setattr(robustness, "load_policy", lambda cfg: calls.append("load") or "policy")
    monkeypatch.setattr(robustness, "evaluate_cell", evaluate_cell)
    return calls


@pytest.mark.parametrize("n", [1, 2, 3, 5, 14, 20])
def test_every_cell_is_in_exactly_one_shard(n, tmp_path):
    cells = _config(tmp_path).cells
    assert len(cells) == 2 * (1 + 3 * 2) and cells[0] == ("reach", "none", 0) and cells[7] == ("push", "none", 0)
    shards = [_config(tmp_path, shard=f"{k}/{n}").shard_cells for k in range(1, n + 1)]
    assert sorted(c for shard in shards for c in shard) == sorted(cells)  # each once, none left out
    assert all(shard == cells[k::n] for k, shard in enumerate(shards))  # K/N: cells K, K+N, ... counting from 1
    assert max(map(len, shards)) - min(map(len, shards)) <= 1


def test_a_rerun_evaluates_only_the_cells_not_recorded(tmp_path, evaluations):
    from lerobot_policy_jepawam.cli.robustness import sweep

    out = tmp_path / "out"
    assert sweep(_config(out, shard="2/3")) == (5, 0)
    second = _config(out, shard="2/3").shard_cells
    assert evaluations == ["load", *second]
    record = json.loads((out / "cells" / "reach" / "camera_1.json").read_text())
    assert record["successes"] == [bool(s) for s in record["successes"]] and len(record["successes"]) == 6
    assert {k: record[k] for k in ("task", "dimension", "level", "seed", "n_episodes", "policy", "policy_type")} == {
        "task": "reach", "dimension": "camera", "level": 1, "seed": 1000, "n_episodes": 6,
        "policy": "checkpoints/act", "policy_type": "act"}
    assert record["pc_success"] == pytest.approx(100 * np.mean(record["successes"])) and record["seconds"] >= 0
    assert {k: record["env"][k] for k in ("type", "task", "image_size", "perturbation", "perturbation_level")} == {
        "type": "jepawam_fetch", "task": "reach", "image_size": 16, "perturbation": "camera", "perturbation_level": 1}

    evaluations.clear()
    assert sweep(_config(out)) == (9, 5)  # the unsharded sweep resumes: only the other shards' cells
    assert evaluations == ["load", *[c for c in _config(out).cells if c not in second]]
    evaluations.clear()
    assert sweep(_config(out)) == (0, 14) and evaluations == []  # all recorded: not even the policy loads


def test_a_cell_draws_the_same_sampling_noise_whichever_cells_ran_before_it(tmp_path, monkeypatch):
    """The real `evaluate_cell`, LeRobot's loop replaced by one whose episodes succeed as the policy's noise falls:
    a cell's episodes are the same first in the process, after others, or in another shard."""
    from types import SimpleNamespace

    import lerobot.envs.factory
    import lerobot.scripts.lerobot_eval

    from lerobot_policy_jepawam.cli.robustness import evaluate_cell

    def eval_policy_all(envs, policy, env_pre, env_post, pre, post, n_episodes, **kwargs):
        noise = torch.rand(n_episodes)  # what a flow-matching policy draws from torch's global stream
        return {"per_task": [{"metrics": {"successes": (noise < 0.5).tolist()}}]}

    monkeypatch.setattr(lerobot.envs.factory, "make_env", lambda *args, **kwargs: None)
    monkeypatch.setattr(lerobot.scripts.lerobot_eval, "eval_policy_all", eval_policy_all)
    cfg = _config(tmp_path, n_episodes=16)
    loaded = SimpleNamespace(policy=SimpleNamespace(config=SimpleNamespace(device="cpu")), env_preprocessor=None,
                             env_postprocessor=None, preprocessor=None, postprocessor=None)
    first, later = cfg.cells[3], cfg.cells[9]
    alone = evaluate_cell(cfg, loaded, later)
    torch.rand(5)  # whatever the process drew meanwhile
    evaluate_cell(cfg, loaded, first)
    assert evaluate_cell(cfg, loaded, later) == alone
    assert evaluate_cell(_config(tmp_path, n_episodes=16, seed=7), loaded, later) != alone  # the seed decides


def test_merged_shards_report_what_one_unsharded_run_reports(tmp_path, evaluations):
    from lerobot_policy_jepawam.cli.robustness import sweep
    from lerobot_policy_jepawam.cli.robustness_reports import markdown, read_records, summarize

    for k in (3, 1, 2):
        sweep(_config(tmp_path / "sharded", shard=f"{k}/3"))
    sweep(_config(tmp_path / "whole"))
    sharded, whole = (summarize(read_records(tmp_path / d)) for d in ("sharded", "whole"))
    assert len(sharded["cells"]) == len(whole["cells"]) == 14
    for key in ("table", "paired", "tasks", "dimensions", "levels", "env", "policy", "seed"):
        assert sharded[key] == whole[key], key
    assert markdown(sharded) == markdown(whole)

    # The table's cells are the records' episodes: reach at level 3 under light, and over both tasks and levels.
    by = {(c["task"], c["dimension"], c["level"]): c["successes"] for c in whole["cells"]}
    rows = {(r["task"], r["level"]): r for r in whole["table"]}
    light = rows["reach", "3"]["light"]
    assert (light["successes"], light["n"]) == (sum(by["reach", "light", 3]), 6)
    pooled = [s for t in ("reach", "push") for lvl in (1, 3) for s in by[t, "layout", lvl]]
    assert rows["all tasks", "all"]["layout"]["pc"] == pytest.approx(100 * np.mean(pooled))
    assert rows["reach", "1"]["robot"] is None  # not swept
    assert rows["push", "1"]["Avg."]["pc"] == pytest.approx(np.mean([rows["push", "1"][d]["pc"] for d in
                                                                     ("camera", "light", "layout")]))
    line = next(line for line in markdown(whole).splitlines() if line.startswith("| reach | 3 |"))
    low, high = (100 * x for x in wilson(sum(by["reach", "light", 3]), 6))
    assert line.split(" | ")[6] == f"{light['pc']:.1f} [{low:.0f}–{high:.0f}]" and line.split(" | ")[4] == "–"
    # Paired: episode k perturbed against episode k unperturbed, pooled over the two tasks.
    camera_1 = next(p for p in whole["paired"] if (p["dimension"], p["level"]) == ("camera", 1))
    plain = by["reach", "none", 0] + by["push", "none", 0]
    assert (camera_1["solved_unperturbed_only"], camera_1["solved_perturbed_only"], camera_1["mcnemar_p"]) == \
        mcnemar(plain, by["reach", "camera", 1] + by["push", "camera", 1]) and camera_1["episodes"] == 12


def test_records_of_another_sweep_are_refused(tmp_path, evaluations):
    from lerobot_policy_jepawam.cli.robustness import sweep
    from lerobot_policy_jepawam.cli.robustness_reports import write_reports

    out = tmp_path / "out"
    sweep(_config(out, shard="2/7"))  # camera_1 of each task
    for changed, message in [(dict(seed=7), "seed 1000 against 7"), (dict(n_episodes=5), "n_episodes 6 against 5"),
                             (dict(policy="checkpoints/diffusion"), "policy 'checkpoints/act' against "
                                                                    "'checkpoints/diffusion'"),
                             (dict(image_size=32), "env.image_size 16 against 32")]:
        with pytest.raises(SystemExit, match=f"camera_1.json is a record of another sweep than this run: {message}. "
                                             "One --output_dir holds"):
            sweep(_config(out, **changed))
    assert evaluations == ["load", *_config(out, shard="2/7").shard_cells]  # nothing ran after the first shard
    # A merge refuses them too: a record of another seed put beside the others.
    record = json.loads((out / "cells" / "push" / "camera_1.json").read_text())
    (out / "cells" / "push" / "camera_3.json").write_text(json.dumps(record | {"seed": 7, "level": 3}))
    with pytest.raises(SystemExit, match=r"camera_3.json is a record of another sweep than .*camera_1.json: seed 7 "
                                         "against 1000"):
        write_reports(out)
    with pytest.raises(SystemExit, match="no records under"):
        write_reports(tmp_path / "empty")


def test_wilson_and_mcnemar_on_known_inputs():
    assert wilson(25, 50) == pytest.approx((0.3664, 0.6336), abs=1e-4)
    assert wilson(0, 50) == pytest.approx((0.0, 0.0713), abs=1e-4)
    assert wilson(50, 50) == pytest.approx((0.9287, 1.0), abs=1e-4)
    assert wilson(1, 3) == pytest.approx((0.0615, 0.7923), abs=1e-4)
    assert mcnemar([True] * 25 + [False] * 25, [False] * 50) == (25, 0, pytest.approx(2 / 2**25))
    assert mcnemar([True, True, True, False, True], [False, False, False, True, True]) == (3, 1, 0.625)  # 2 * 5 / 16
    assert mcnemar([True, False] * 4, [False, True] * 4) == (4, 4, 1.0)
    assert mcnemar([True, False], [True, False]) == (0, 0, 1.0)


@pytest.fixture
def metaworld_checkpoint(backbones, tmp_path) -> Path:
    """An untrained tiny JEPA-WAM for `--env.type=jepawam_metaworld`, with the MetaWorld preset's chunk (32 actions,
    all executed): 16 policy calls in a 500-step episode."""
    return _tiny_checkpoint(backbones, tmp_path / "metaworld_model", ["observation.image"], 4, chunk_size=32,
                            n_action_steps=32)


@pytest.mark.slow
def test_jepawam_robustness_on_metaworld_in_two_shards_then_merged(metaworld_checkpoint, tmp_path, monkeypatch,
                                                                   capsys):
    """One real MetaWorld sweep at CI size, a cell per shard: reach-v3 in distribution (shard 1/2) and under camera
    at level 1 (shard 2/2), one 500-step episode each (LeRobot's env has no shorter cap; a cell costs 25-45 s on 2
    shared cores), 32 px, then merged: the table pairs the two shards' episodes."""
    from lerobot_policy_jepawam.cli import robustness

    out = tmp_path / "robustness"
    sweep = ["jepawam-robustness", "--env.type=jepawam_metaworld", "--env.task=reach-v3", "--env.image_size=32",
             f"--policy.path={metaworld_checkpoint}", "--policy.device=cpu", "--eval.n_episodes=1",
             "--eval.batch_size=1", "--dimensions=camera", "--levels=1", "--videos_per_cell=0", f"--output_dir={out}"]
    cells = out / "cells" / "reach-v3"
    for shard, recorded in (("1/2", {"in_distribution"}), ("2/2", {"in_distribution", "camera_1"})):
        monkeypatch.setattr(sys, "argv", [*sweep, f"--shard={shard}"])
        robustness.main()
        assert {p.stem for p in cells.glob("*.json")} == recorded and not (out / "robustness.md").exists()
    monkeypatch.setattr(sys, "argv", [*sweep, "--shard=1/2"])
    robustness.main()  # resumed: its cell is recorded, so nothing runs
    assert "shard 1/2: 0 cells run, 1 already recorded" in capsys.readouterr().out

    monkeypatch.setattr(sys, "argv", ["jepawam-robustness", "--merge=true", f"--output_dir={out}"])  # no policy
    robustness.main()
    records = {p.stem: json.loads(p.read_text()) for p in cells.glob("*.json")}
    for name, record in records.items():
        assert len(record["successes"]) == record["n_episodes"] == 1 and record["seed"] == 1000
        assert record["policy"] == str(metaworld_checkpoint.resolve()) and record["policy_type"] == "jepa_wam"
        env = record["env"]
        assert (env["type"], env["task"], env["image_size"]) == ("jepawam_metaworld", "reach-v3", 32)
        assert (env["perturbation"], env["perturbation_level"]) == ({"in_distribution": None}.get(name, "camera"), 1)
    summary = json.loads((out / "robustness.json").read_text())
    assert summary["tasks"] == ["reach-v3"] and summary["levels"] == [1] and len(summary["cells"]) == 2

    def shown(name):
        [success] = records[name]["successes"]
        low, high = (100 * x for x in wilson(int(success), 1))
        return f"{100.0 * success:.1f} [{low:.0f}–{high:.0f}]"

    [row] = [line.split(" | ") for line in (out / "robustness.md").read_text().splitlines()
             if line.startswith("| reach-v3 |")]
    assert row[1:4] == ["1", shown("in_distribution"), shown("camera_1")] and row[4:10] == ["–"] * 6
    [paired] = summary["paired"]
    plain, moved = records["in_distribution"]["successes"][0], records["camera_1"]["successes"][0]
    assert (paired["dimension"], paired["episodes"], paired["solved_unperturbed_only"],
            paired["solved_perturbed_only"]) == ("camera", 1, int(plain and not moved), int(moved and not plain))
    for png in ("robustness.png", "perturbations.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
