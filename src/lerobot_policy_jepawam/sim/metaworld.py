"""`--env.type=jepawam_metaworld`: LeRobot's MetaWorld env (`--env.type=metaworld`) at a render a CPU can afford.

All but the render is LeRobot's: its `MetaworldEnv` class built by its own factory (`create_metaworld_envs`), so
the same tasks and difficulty groups, instruction texts, reset seeds, 500-step episodes that end on success, and
the `corner2` camera where LeRobot moves it, flipped as LeRobot flips it. Three settings of MetaWorld's MuJoCo
renderer are added; they change the pixels, not the view:

- `image_size`: the frame's side. LeRobot's env renders 480 x 480 whatever its `observation_width` says.
- `shadow_size`: the shadow map's side in texels (`vis.quality.shadowsize`); MetaWorld's own is 4096, 0 casts no
  shadows. The shadow map, not the frame size, is what a software renderer pays for: a push-v3 frame costs
  115-160 ms at LeRobot's settings, 104 ms at 128 px with the 4096 map and 28 ms at 128 px without shadows.
- `multisample`: MuJoCo's 4x multisampling of the offscreen frame (`vis.quality.offsamples`), LeRobot's; off, the
  edges alias and a software renderer draws a 128-px frame in half the time (docs/benchmarks.md), at a cost in
  success to a policy trained on multisampled frames (docs/metaworld.md), so it stays on by default.

Beside them, one cost that changes no pixel is dropped: MuJoCo draws the scene a second time for MetaWorld's four
reflective materials unless reflections are off (`mjRND_REFLECTION`), and no task's `corner2` view shows one, so
they are off. `benchmarks/metaworld_frames.py` checks it frame for frame on all fifty v3 tasks, at 128 px without
shadows and at LeRobot's 480 px with its shadow map, where the frames are then LeRobot's bit for bit
(docs/benchmarks.md).

    lerobot-eval --env.type=jepawam_metaworld --env.task=reach-v3,push-v3 --policy.path=CHECKPOINT

`perturbation` (off by default) applies one of LIBERO-Plus's seven robustness dimensions at level 1-5, on top of
LeRobot's env (sim/metaworld_perturbations.py); demonstrations (`jepawam-demos`) are never perturbed.

A policy trained on these frames also runs on LeRobot's stock env (`--env.type=metaworld`): jepa_wam resizes a frame
of another size to the one it was trained on (`policies/jepa_wam/camera_frames.py`). It loses success there to the
shadows it never saw (docs/metaworld.md), so train at the render you evaluate at.
"""

from dataclasses import dataclass

import gymnasium as gym
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.envs.configs import MetaworldEnv as MetaworldEnvConfig

from lerobot_policy_jepawam.sim.rendering import headless
from lerobot_policy_jepawam.sim.tasks import check_perturbation

MT10 = "mt10"  # MetaWorld's standard ten tasks, a group beside LeRobot's difficulty groups
METAWORLD_LEVELS = (1, 2, 3, 4, 5)  # the perturbations' severities (sim/metaworld_perturbations.py)


def metaworld_tasks(spec: str) -> list[str]:
    """`--env.task` -> MetaWorld v3 task names: a comma list of tasks, LeRobot's difficulty groups (easy, medium,
    hard, very_hard) and `mt10`."""
    from lerobot.envs.metaworld import DIFFICULTY_TO_TASKS, TASK_DESCRIPTIONS
    from metaworld.env_dict import MT10_V3

    groups = DIFFICULTY_TO_TASKS | {MT10: list(MT10_V3)}
    tasks = []
    for name in (t.strip() for t in (spec or "").split(",") if t.strip()):
        if name not in groups and name not in TASK_DESCRIPTIONS:
            raise ValueError(f"unknown `env.task` {name!r}: give MetaWorld v3 task names (e.g. reach-v3,push-v3; "
                             f"LeRobot's default metaworld-push-v2 is not one) or a group of {sorted(groups)}")
        tasks += groups.get(name, [name])
    if not tasks:
        raise ValueError("`env.task` is empty: give MetaWorld v3 task names (e.g. --env.task=reach-v3,push-v3)")
    return list(dict.fromkeys(tasks))


@EnvConfig.register_subclass("jepawam_metaworld")
@dataclass
class JepaWamMetaworldEnvConfig(MetaworldEnvConfig):
    """LeRobot's `--env.type=metaworld` with its render's frame size and shadow map as settings."""

    # The frame's side in pixels (LeRobot's env: 480).
    image_size: int = 128
    # The shadow map's side in texels (LeRobot's env: MetaWorld's 4096); 0 casts no shadows.
    shadow_size: int = 0
    # MuJoCo's multisampling of the frame (LeRobot's env: on); off aliases the edges and renders faster.
    multisample: bool = True
    # Robustness evaluation, off by default: one of sim/tasks.PERTURBATIONS at level 1-5.
    perturbation: str | None = None
    perturbation_level: int = 1

    def __post_init__(self):
        super().__post_init__()
        check_perturbation(self.perturbation, self.perturbation_level, METAWORLD_LEVELS)
        if self.image_size < 1 or self.shadow_size < 0:
            raise ValueError(f"`env.image_size` must be positive and `env.shadow_size` 0 (no shadows) or more, got "
                             f"{self.image_size} and {self.shadow_size}")
        for key, feature in self.features.items():
            if feature.type is FeatureType.VISUAL:
                self.features[key] = PolicyFeature(FeatureType.VISUAL, (self.image_size, self.image_size, 3))

    @property
    def gym_kwargs(self) -> dict:
        # LeRobot's env takes the frame size for its observation space only; `set_render` makes the frames match.
        return super().gym_kwargs | {"observation_width": self.image_size, "observation_height": self.image_size}

    def set_render(self, env):
        """LeRobot's `MetaworldEnv` -> the same env, rendering at this config's settings from its first frame on."""
        import mujoco  # after `headless()`: MuJoCo reads its GL backend when imported

        env._ensure_env()  # LeRobot builds MetaWorld's env on first use; the renderer reads these when it starts
        model, renderer = env._env.model, env._env.mujoco_renderer
        renderer.width = renderer.height = self.image_size
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.image_size)
        model.vis.global_.offheight = max(model.vis.global_.offheight, self.image_size)
        model.vis.quality.shadowsize = self.shadow_size
        if not self.multisample:
            model.vis.quality.offsamples = 0
        # The renderer's GL context, made now so that it reads the settings above; its scene keeps the flag.
        scene = renderer._get_viewer(env._env.render_mode).scn
        scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        return env

    def build(self, env):
        """LeRobot's `MetaworldEnv` -> the env `lerobot-eval` steps: the same env rendering at this config's settings,
        or, with `perturbation` set, that env perturbed (`MetaworldPerturbation`)."""
        if self.perturbation is None:
            return self.set_render(env)
        from lerobot_policy_jepawam.sim.metaworld_perturbations import MetaworldPerturbation

        return MetaworldPerturbation(env, self)

    def create_envs(self, n_envs: int, use_async_envs: bool = False) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        from lerobot.envs.metaworld import create_metaworld_envs
        from lerobot.envs.utils import _LazyAsyncVectorEnv

        headless()

        def vector_env(env_fns):
            # Each env is built and set where LeRobot's factory runs: in the worker process when asynchronous.
            env_fns = [lambda make=make: self.build(make()) for make in env_fns]
            # LeRobot's own choice of vector env (`_make_vec_env_cls`, `create_metaworld_envs`).
            if use_async_envs and n_envs > 1:
                return _LazyAsyncVectorEnv(env_fns)
            return gym.vector.SyncVectorEnv(env_fns)

        return create_metaworld_envs(self.task, n_envs, self.gym_kwargs, vector_env)
