"""LIBERO-Plus's seven perturbation dimensions on LeRobot's MetaWorld env, each at levels 1-5.

`--env.type=jepawam_metaworld --env.perturbation=light --env.perturbation_level=3` wraps LeRobot's own
`MetaworldEnv`, as `JepaWamMetaworldEnvConfig` builds it, in `MetaworldPerturbation`. The tasks, reset seeds,
500-step cap, success check and instructions stay LeRobot's, and one dimension changes, as in a LIBERO-Plus variant:

- camera: `corner2` turns in azimuth and elevation about the point where its optical axis meets the table, moves
  nearer or farther, and stays aimed at that point;
- robot: the hand starts away from MetaWorld's `hand_init_pos`, inside MetaWorld's hand bounds;
- language: a paraphrase of LeRobot's instruction from metaworld_paraphrases.json, two per task and level:
  synonyms at level 1 up to wordy rewrites with irrelevant context at 5;
- light: intensity, direction and colour of the three scene lights and the headlight;
- background: the table and floor take a colour from `COLOURS`; from level 3 the floor, and from level 4 the
  table too, take a pattern texture;
- noise: each episode draws one of LIBERO-Plus's five ImageNet-C corruptions (motion blur, Gaussian noise, zoom
  blur, glass blur, fog). It is applied to the frame the policy receives and to the frame videos render;
- layout: MetaWorld draws its object and goal positions in a band beyond the box it samples from
  (`_random_reset_space`), kept on the table and inside the hand's bounds. Distractors stand on the table.

Background's pattern textures and layout's distractors are added to MetaWorld's XML through `mujoco.MjSpec`. The
compiled model replaces MetaWorld's before the renderer's context is made, since the context uploads textures only
once; an episode then picks materials and tints them, so every env of a process holds the same textures. A
distractor is a static body with no joint and no collisions (contype = conaffinity = 0): the hand and the objects
pass through it. The added bodies come last, so MetaWorld's qpos, indices and physics stay bit-identical;
tests/test_metaworld_perturbations.py replays an expert on both models to check this.

A level is a band of magnitudes. Each episode draws inside the band from its reset seed, so a seed and level
always give the same perturbation; the levels of one seed draw in the same order, so their signs, directions and
noise corruption mostly agree. LeRobot's `step` resets its env itself, without a seed, once an episode succeeds;
that reset keeps the perturbation, except for layout, whose objects MetaWorld then places within its own box.
"""

from lerobot_policy_jepawam.sim.rendering import headless

headless()  # before the mujoco import below, which reads the GL backend once

import json
from pathlib import Path

import cv2
import gymnasium as gym
import mujoco
import numpy as np

from lerobot_policy_jepawam.sim.tasks import PERTURBATIONS, band

# Per-level upper bounds of each band: level L draws in (bound[L-2], bound[L-1]], level 1 in (bound[0]/2, bound[0]].
CAMERA_BANDS = {"azimuth": (6.0, 12.0, 18.0, 24.0, 30.0), "elevation": (3.0, 6.0, 9.0, 12.0, 15.0),
                "distance": (0.06, 0.12, 0.18, 0.24, 0.3)}  # ± degrees, ± degrees, ± share of the distance
ROBOT_BAND = (0.02, 0.04, 0.06, 0.08, 0.1)  # metres from hand_init_pos, at most 30° above or below the horizontal
LIGHT_BANDS = {"intensity": (0.15, 0.3, 0.45, 0.6, 0.75), "tilt": (12.0, 24.0, 36.0, 48.0, 60.0),
               "tint": (0.12, 0.24, 0.36, 0.48, 0.6)}  # ± share, degrees, share of a random hue
BACKGROUND_COLOUR = (0.4, 0.55, 0.7, 0.85, 1.0)  # share of a COLOURS entry in the table's and the floor's colour
BACKGROUND_TEXTURED = (0, 0, 1, 2, 2)  # surfaces with a pattern texture: the floor, then the table too
LAYOUT_BAND = (0.02, 0.04, 0.06, 0.08, 0.1)  # metres beyond MetaWorld's box (Chebyshev distance in x and y)
DISTRACTORS = (1, 1, 2, 2, 3)  # distractors on the table, per level
SEVERITIES = (1.0, 2.0, 3.0, 4.0, 5.0)  # noise: level L draws an ImageNet-C severity in (L-1, L], level 1 (0.5, 1]
NOISE = {  # ImageNet-C's parameters at severity 0 (no change) to 5, interpolated; pixel sizes are at its 224 px
    "motion_blur": ((0, 0), (10, 3), (15, 5), (15, 8), (15, 12), (20, 15)),  # streak radius, sigma (px)
    "gaussian_noise": ((0,), (0.08,), (0.12,), (0.18,), (0.26,), (0.38,)),  # std, a share of full scale
    "zoom_blur": ((1,), (1.11,), (1.16,), (1.21,), (1.26,), (1.31,)),  # the largest of the averaged zooms
    "glass_blur": ((0, 0, 2), (0.7, 1, 2), (0.9, 2, 1), (1, 2, 3), (1.1, 3, 2), (1.5, 4, 2)),  # sigma, shift, rounds
    "fog": ((0, 2), (1.5, 2), (2, 2), (2.5, 1.7), (2.5, 1.5), (3, 1.4)),  # amount, decay between octaves
}
COLOURS = ((0.85, 0.2, 0.2), (0.2, 0.5, 0.9), (0.25, 0.7, 0.3), (0.95, 0.8, 0.2), (0.6, 0.3, 0.75),
           (0.95, 0.55, 0.15), (0.12, 0.12, 0.12), (0.95, 0.5, 0.7), (0.45, 0.3, 0.2), (0.3, 0.75, 0.75))
PARAPHRASES = json.loads(Path(__file__).with_name("metaworld_paraphrases.json").read_text())
_PATTERNS = ((mujoco.mjtBuiltin.mjBUILTIN_CHECKER, mujoco.mjtMark.mjMARK_NONE),
             (mujoco.mjtBuiltin.mjBUILTIN_GRADIENT, mujoco.mjtMark.mjMARK_NONE),
             (mujoco.mjtBuiltin.mjBUILTIN_FLAT, mujoco.mjtMark.mjMARK_RANDOM),
             (mujoco.mjtBuiltin.mjBUILTIN_FLAT, mujoco.mjtMark.mjMARK_EDGE))  # checks, gradient, dots, grid
_SURFACES = {"floor": ("basic_floor", mujoco.mjtTexture.mjTEXTURE_2D, 12.0),
             "table": ("table_wood", mujoco.mjtTexture.mjTEXTURE_CUBE, 2.0)}  # MetaWorld's material, texture, repeat
_SHAPES = (mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_SPHERE)
_DISTRACTOR_SIZE = (0.02, 0.04)  # metres: half of a distractor's height and width
_DISTRACTOR_AREA = ((-0.55, 0.3), (0.4, 0.75))  # table top corner2 sees whole (not behind the arm's shoulder)
_CLEARANCE = 0.15  # metres between a distractor and where an object, a goal or the hand can start
_TABLE = ((-0.62, 0.28), (0.62, 0.95))  # table top x, y inside its retaining walls
_HIDDEN = 3  # a geom group MuJoCo's default visual options leave undrawn
_IMAGENET_C_SIZE = 224
_ZOOMS = 10  # zoomed copies averaged by zoom blur


def _rotation(axis, angle: float) -> np.ndarray:
    quat, mat = np.zeros(4), np.zeros(9)
    mujoco.mju_axisAngle2Quat(quat, np.asarray(axis, float) / np.linalg.norm(axis), angle)
    mujoco.mju_quat2Mat(mat, quat)
    return mat.reshape(3, 3)


class MetaworldPerturbation(gym.Wrapper):
    """LeRobot's `MetaworldEnv` under `env_cfg.perturbation` at `env_cfg.perturbation_level`, rendering at
    `env_cfg`'s settings; each `reset(seed=...)` draws that episode's perturbation."""

    def __init__(self, env, env_cfg):
        super().__init__(env)
        self.dimension, self.level = env_cfg.perturbation, env_cfg.perturbation_level
        env._ensure_env()
        edit = {"background": _add_patterns, "layout": _add_distractors}.get(self.dimension)
        if edit:
            _recompile(env._env, edit)
        env_cfg.set_render(env)
        self._mw, self._defaults = env._env, _read_defaults(env._env)
        self._size = env.observation_space["pixels"].shape[0]
        self._step, self._corrupt = 0, None

    def reset(self, *, seed: int | None = None, options=None):
        if seed is None:  # drawn from the env's generator, which the first seeded reset seeds
            seed = int(self.np_random.integers(2**31))
        rng = np.random.default_rng([seed, PERTURBATIONS.index(self.dimension)])
        self._step = 0
        mw, defaults, level = self._mw, self._defaults, self.level
        if self.dimension == "camera":
            _move_camera(mw.model, defaults, rng, level)
        elif self.dimension == "robot":
            mw.hand_init_pos = _displaced_hand(mw, defaults["hand"], rng, level)
        elif self.dimension == "language":
            self.env.unwrapped.task_description = str(rng.choice(PARAPHRASES[self.env.unwrapped.task][level - 1]))
        elif self.dimension == "light":
            _relight(mw.model, defaults, rng, level)
        elif self.dimension == "background":
            _repaint(mw.model, defaults, rng, level)
        elif self.dimension == "noise":
            name = list(NOISE)[rng.integers(len(NOISE))]
            self._corrupt = _corruption(name, band(rng, SEVERITIES, level, signed=False), rng, seed, self._size)
        elif self.dimension == "layout":
            _place_distractors(mw, defaults, rng, level)
            # MetaWorld redraws its positions until they suit the task (objects far enough apart), so for this
            # reset it gets a function that draws from the band, not one frozen vector.
            mw._get_state_rand_vec = lambda: _beyond_the_box(mw, rng, level)
        try:
            obs, info = self.env.reset(seed=seed, options=options)
        finally:
            mw.__dict__.pop("_get_state_rand_vec", None)  # MetaWorld's own method again
        return self._sensor(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._step += 1
        return self._sensor(obs), reward, terminated, truncated, info

    def render(self):
        frame = self.env.render()
        return frame if self._corrupt is None else self._corrupt(frame, self._step)

    def _sensor(self, obs: dict) -> dict:
        return obs if self._corrupt is None else obs | {"pixels": self._corrupt(obs["pixels"], self._step)}


def first_frame(env_cfg, task: str, seed: int) -> tuple[np.ndarray, str]:
    """The first frame (H x W x 3 uint8) and instruction of `task` reset at `seed` through `env_cfg`, perturbed as it
    says; the env is closed after."""
    from lerobot.envs.metaworld import MetaworldEnv

    env = env_cfg.build(MetaworldEnv(task=task, **env_cfg.gym_kwargs))
    try:
        obs, _ = env.reset(seed=seed)
        return obs["pixels"], env.get_wrapper_attr("task_description")
    finally:
        env.close()


# --- model edits (compiled before the renderer's context is made) ---------------------------------------


def _recompile(mw, edit) -> None:
    """MetaWorld's XML with `edit` applied, swapped into its env with what was set on the model it built: the mocap
    weld (MetaWorld), corner2's pose (LeRobot), the framebuffer (gymnasium) and the last reset's object poses. A
    reset starts from the latter (MetaWorld settles the hand before it moves the objects), so they are kept too."""
    spec = mujoco.MjSpec.from_file(mw.model_name)
    edit(spec)
    old, model = mw.model, spec.compile()
    for name in ("body_pos", "body_quat", "site_pos", "cam_pos", "cam_quat", "eq_data"):
        getattr(model, name)[: len(getattr(old, name))] = getattr(old, name)  # the added bodies come last
    model.vis.global_.offwidth, model.vis.global_.offheight = old.vis.global_.offwidth, old.vis.global_.offheight
    mw.model = mw.mujoco_renderer.model = model
    mw.data = mw.mujoco_renderer.data = mujoco.MjData(model)
    # MetaWorld keeps these as views into its MjData: they move with the new one.
    mw.init_left_pad, mw.init_right_pad = mw.get_body_com("leftpad"), mw.get_body_com("rightpad")


def _add_patterns(spec) -> None:
    """Grey patterns the surfaces' colour tints, as materials for the floor (2-D) and the table (cube textures)."""
    for surface, (_, kind, repeat) in _SURFACES.items():
        for i, (builtin, mark) in enumerate(_PATTERNS):
            name = f"perturb_{surface}_{i}"
            spec.add_texture(name=name, type=kind, builtin=builtin, mark=mark, width=64, height=64,
                             rgb1=[1.0, 1.0, 1.0], rgb2=[0.45, 0.45, 0.45], markrgb=[0.2, 0.2, 0.2],
                             random=0.05 if mark == mujoco.mjtMark.mjMARK_RANDOM else 0.0)
            spec.add_material(name=name, texrepeat=[repeat, repeat]).textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] \
                = name


def _add_distractors(spec) -> None:
    for i, shape in enumerate(_SHAPES):
        body = spec.worldbody.add_body(name=f"distractor{i}", pos=[0.0, 0.0, -1.0])
        body.add_geom(name=f"distractor{i}", type=shape, size=[_DISTRACTOR_SIZE[0]] * 3, contype=0, conaffinity=0,
                      group=_HIDDEN)


def _read_defaults(mw) -> dict:
    model = mw.model

    def material(name):
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, name)

    table = model.body("tablelink").id
    boxes = (model.geom_bodyid == table) & (model.geom_type == mujoco.mjtGeom.mjGEOM_BOX) & (model.geom_group == 1)
    geoms = {"floor": [model.geom("floor").id],
             "table": np.flatnonzero((model.geom_bodyid == table) & (model.geom_matid == material("table_wood")))}
    surfaces = {surface: {"geoms": geoms[surface], "material": material(name),
                          "rgba": model.mat_rgba[material(name)].copy(),
                          "patterns": [material(f"perturb_{surface}_{i}") for i in range(len(_PATTERNS))]}
                for surface, (name, _, _) in _SURFACES.items()}
    camera = mw.mujoco_renderer.camera_id
    return {
        "camera": (camera, model.cam_pos[camera].copy(), model.cam_quat[camera].copy()),
        "table_top": float(model.body_pos[table, 2] + (model.geom_pos[boxes, 2] + model.geom_size[boxes, 2]).max()),
        "hand": np.array(mw.hand_init_pos, dtype=float),
        "light": {key: getattr(model, f"light_{key}").copy() for key in ("dir", "diffuse", "specular")},
        "headlight": {key: getattr(model.vis.headlight, key).copy() for key in ("diffuse", "ambient")},
        "surfaces": surfaces,
    }


# --- per-episode draws ------------------------------------------------------------------------------


def _move_camera(model, defaults: dict, rng, level: int) -> None:
    camera, pos, quat = defaults["camera"]
    frame = np.zeros(9)
    mujoco.mju_quat2Mat(frame, quat)
    frame = frame.reshape(3, 3)
    forward = -frame[:, 2]  # a MuJoCo camera looks along its -z
    target = pos + forward * (defaults["table_top"] - pos[2]) / forward[2]
    offset = pos - target
    # Turning the camera and its offset from the target together keeps the target on its optical axis.
    turn = (_rotation([0.0, 0.0, 1.0], np.radians(band(rng, CAMERA_BANDS["azimuth"], level)))
            @ _rotation(np.cross(offset, [0.0, 0.0, 1.0]), np.radians(band(rng, CAMERA_BANDS["elevation"], level))))
    model.cam_pos[camera] = target + (1.0 + band(rng, CAMERA_BANDS["distance"], level)) * turn @ offset
    turned = np.zeros(4)
    mujoco.mju_mat2Quat(turned, (turn @ frame).ravel())
    model.cam_quat[camera] = turned


def _displaced_hand(mw, default: np.ndarray, rng, level: int) -> np.ndarray:
    radius = band(rng, ROBOT_BAND, level, signed=False)
    while True:  # every task's start leaves the widest band room on some side within MetaWorld's bounds
        heading, pitch = rng.uniform(0.0, 2 * np.pi), rng.uniform(-np.pi / 6, np.pi / 6)
        hand = default + radius * np.array([np.cos(pitch) * np.cos(heading), np.cos(pitch) * np.sin(heading),
                                            np.sin(pitch)])
        if np.all((hand >= mw.mocap_low) & (hand <= mw.mocap_high)):
            return hand


def _relight(model, defaults: dict, rng, level: int) -> None:
    scale = 1.0 + band(rng, LIGHT_BANDS["intensity"], level)
    heading = rng.uniform(0.0, 2 * np.pi)
    turn = _rotation([np.cos(heading), np.sin(heading), 0.0],
                     np.radians(band(rng, LIGHT_BANDS["tilt"], level, signed=False)))
    hue = rng.uniform(0.0, 1.0, 3)
    tint = 1.0 - band(rng, LIGHT_BANDS["tint"], level, signed=False) * (1.0 - hue / hue.max())
    light, head = defaults["light"], defaults["headlight"]
    model.light_dir[:] = light["dir"] @ turn.T
    model.light_diffuse[:] = light["diffuse"] * scale * tint
    model.light_specular[:] = light["specular"] * scale
    model.vis.headlight.diffuse[:] = head["diffuse"] * scale * tint
    model.vis.headlight.ambient[:] = head["ambient"] * scale * tint


def _repaint(model, defaults: dict, rng, level: int) -> None:
    share = band(rng, BACKGROUND_COLOUR, level, signed=False)
    for i, surface in enumerate(_SURFACES):
        d = defaults["surfaces"][surface]
        material = int(rng.choice(d["patterns"])) if i < BACKGROUND_TEXTURED[level - 1] else d["material"]
        model.geom_matid[d["geoms"]] = material
        colour = np.array(COLOURS[rng.integers(len(COLOURS))])
        model.mat_rgba[material, :3] = (1 - share) * d["rgba"][:3] + share * colour


def _reachable(mw) -> tuple[np.ndarray, np.ndarray]:
    """x, y bounds where an object stays on the table and the hand can reach it."""
    return np.maximum(mw.mocap_low[:2], _TABLE[0]), np.minimum(mw.mocap_high[:2], _TABLE[1])


def _beyond_the_box(mw, rng, level: int) -> np.ndarray:
    """A vector for MetaWorld's `_get_state_rand_vec` (object and goal positions, x y z each) at a Chebyshev
    distance in the level's band beyond MetaWorld's box, along the x and y axes MetaWorld randomises."""
    low, high = mw._random_reset_space.low, mw._random_reset_space.high
    axes = np.flatnonzero((np.arange(low.size) % 3 < 2) & (high > low))
    room_low, room_high = (bound[axes % 3] for bound in _reachable(mw))
    beyond = band(rng, LAYOUT_BAND, level, signed=False)
    while True:  # every task's box leaves the widest band room on some side (checked on all fifty)
        vec = rng.uniform(low, high)
        vec[axes] = rng.uniform(low[axes] - beyond, high[axes] + beyond)
        out = rng.choice(axes)
        vec[out] = rng.choice((low[out] - beyond, high[out] + beyond))
        if np.all((vec[axes] >= room_low) & (vec[axes] <= room_high)):
            mw._last_rand_vec = vec
            return vec


def _place_distractors(mw, defaults: dict, rng, level: int) -> None:
    """This level's distractors where the table is clear of every place an object, a goal or the hand can start;
    the others hidden."""
    model, reach = mw.model, LAYOUT_BAND[level - 1]
    low, high = (bound.reshape(-1, 3)[:, :2] for bound in (mw._random_reset_space.low, mw._random_reset_space.high))
    keep_off = [*zip(low - reach, high + reach, strict=True), (defaults["hand"][:2], defaults["hand"][:2])]
    for i in range(len(_SHAPES)):
        geom, body = model.geom(f"distractor{i}").id, model.body(f"distractor{i}").id
        model.geom_group[geom] = 0 if i < DISTRACTORS[level - 1] else _HIDDEN
        if i >= DISTRACTORS[level - 1]:
            continue
        candidates = rng.uniform(*_DISTRACTOR_AREA, (32, 2))
        clearance = np.min([np.linalg.norm(np.maximum(np.maximum(lo - candidates, candidates - hi), 0.0), axis=1)
                            for lo, hi in keep_off], axis=0)
        clear = clearance >= _CLEARANCE
        xy = candidates[np.argmax(clear) if clear.any() else np.argmax(clearance)]
        size = rng.uniform(*_DISTRACTOR_SIZE)
        model.geom_size[geom] = size
        model.geom_rgba[geom] = [*COLOURS[rng.integers(len(COLOURS))], 1.0]
        model.body_pos[body] = [*xy, defaults["table_top"] + size]
        keep_off.append((xy, xy))


# --- sensor noise (ImageNet-C, Hendrycks & Dietterich 2019, as LIBERO-Plus applies it) ----------------------


def _corruption(name: str, severity: float, rng, seed: int, size: int):
    """An episode's corruption `name` at ImageNet-C `severity` (0-5) of a `size` x `size` frame: (frame, step) ->
    frame. Its random parts are drawn from `rng` now, except Gaussian noise, drawn per (episode `seed`, step), so
    re-rendering a frame gives the same pixels."""
    rows = np.array(NOISE[name], dtype=float)
    below = int(np.ceil(severity)) - 1
    params = rows[below] + (severity - below) * (rows[below + 1] - rows[below])
    pixels = size / _IMAGENET_C_SIZE
    if name == "gaussian_noise":
        def corrupt(frame, step):
            noise = np.random.default_rng([seed, step]).normal(0.0, 255 * params[0], frame.shape)
            return np.clip(frame + noise, 0, 255).astype(np.uint8)
    elif name == "motion_blur":
        kernel = _streak(params[0] * pixels, params[1] * pixels, rng.uniform(-45.0, 45.0))

        def corrupt(frame, step):
            return cv2.filter2D(frame, -1, kernel, borderType=cv2.BORDER_REFLECT)
    elif name == "zoom_blur":
        zooms = [cv2.getRotationMatrix2D(((size - 1) / 2, (size - 1) / 2), 0.0, z)
                 for z in np.linspace(1.0, params[0], _ZOOMS)[1:]]

        def corrupt(frame, step):
            copies = [cv2.warpAffine(frame, zoom, (size, size), flags=cv2.INTER_LINEAR) for zoom in zooms]
            return np.mean([frame, *copies], axis=0).round().astype(np.uint8)
    elif name == "glass_blur":
        sigma, shift, rounds = params[0] * pixels, params[1] * pixels, max(1, round(params[2]))
        # ImageNet-C swaps each pixel with a neighbour up to `shift` away, `rounds` times: one static field of the
        # summed displacements here, the glass's.
        moved = np.indices((size, size))[::-1] + rng.uniform(-shift, shift, (rounds, 2, size, size)).sum(0)
        map_x, map_y = moved.astype(np.float32)

        def corrupt(frame, step):
            shuffled = cv2.remap(cv2.GaussianBlur(frame, (0, 0), sigma), map_x, map_y, cv2.INTER_LINEAR,
                                 borderMode=cv2.BORDER_REFLECT)
            return cv2.GaussianBlur(shuffled, (0, 0), sigma)
    else:
        amount = params[0]
        fog = 255 * amount * _fractal(rng, size, params[1])[..., None]

        def corrupt(frame, step):
            peak = float(frame.max())
            return np.clip((frame + fog) * peak / (peak + 255 * amount), 0, 255).astype(np.uint8)
    return corrupt


def _streak(radius: float, sigma: float, angle: float) -> np.ndarray:
    """Motion blur's kernel, as ImageNet-C's (ImageMagick's): a one-sided Gaussian streak `radius` px long."""
    length = max(1, int(np.ceil(radius)))
    steps = np.arange(length + 1)
    kernel = np.zeros((2 * length + 1, 2 * length + 1), np.float32)
    np.add.at(kernel, (np.rint(length + steps * np.sin(np.radians(angle))).astype(int),
                       np.rint(length + steps * np.cos(np.radians(angle))).astype(int)),
              np.exp(-steps**2 / (2 * sigma**2)))
    return kernel / kernel.sum()


def _fractal(rng, size: int, decay: float) -> np.ndarray:
    """Fog's pattern in [0, 1], ImageNet-C's plasma fractal in spirit: octaves of smooth noise, each `decay` times
    fainter than the coarser one."""
    fog, cells = np.zeros((size, size), np.float32), 2
    while cells <= size:
        grid = rng.uniform(-1.0, 1.0, (cells, cells)).astype(np.float32)
        fog += cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC) / decay ** np.log2(cells)
        cells *= 2
    return (fog - fog.min()) / (fog.max() - fog.min())
