"""LIBERO-Plus's seven perturbation dimensions on the embedded Fetch tasks, each at severities 1-3.

`FetchLanguageEnv(task, perturbation="light", perturbation_level=2)` (or `--env.perturbation=light
--env.perturbation_level=2`) perturbs one dimension, as each LIBERO-Plus variant does:

- camera: both views' azimuth, elevation and distance offset from the training poses;
- robot: the gripper starts displaced from its training start pose (the arm follows it there);
- language: the instruction is a paraphrase no demonstration uses (synonyms, then rephrasings, then wordy
  rewrites with irrelevant context);
- light: intensity, direction and colour of the scene light and the headlight;
- background: table and floor colours, from level 2 also textures (floor, then the table too);
- noise: each episode draws one sensor corruption: Gaussian pixel noise, Gaussian blur or JPEG compression;
- layout: the block and the target spawn beyond the ±15 cm training range (a band further out per level), and a
  blue distractor block stands on the table.

A level is a band of magnitudes, not a point: an episode draws its offsets inside that band from its own seed
(the one the env draws for its simulator), so episode k of a sweep meets the same perturbation every run,
and, since every dimension and level reuses that seed, the same goals and blocks as in-distribution episode k.
Everything acts on the simulator or on rendered frames, so it shows in rollout videos as well as observations.
"""

from lerobot_policy_jepawam.sim.rendering import headless

headless()  # before the mujoco import below, which reads the GL backend once

import cv2
import mujoco
import numpy as np

from lerobot_policy_jepawam.sim.tasks import CAMERA_NAMES, PERTURBATIONS, band, check_perturbation

# Per-level upper bounds of each band; level L draws magnitudes in (bound[L-2], bound[L-1]], level 1 in
# (bound[0]/2, bound[0]].
CAMERA_BANDS = {"azimuth": (10.0, 20.0, 30.0), "elevation": (5.0, 10.0, 15.0), "distance": (0.1, 0.2, 0.3)}
ROBOT_BAND = (0.03, 0.06, 0.09)  # metres of horizontal gripper displacement; it is also lifted 25-50 % of the bound
LIGHT_BANDS = {"intensity": (0.25, 0.45, 0.65), "tilt": (20.0, 40.0, 60.0), "tint": (0.2, 0.4, 0.6)}
BACKGROUND_COLOUR = (0.4, 0.7, 1.0)  # share of a random colour mixed into the table and floor colours
NOISE = {"gaussian": (8.0, 16.0, 32.0), "blur": (0.7, 1.4, 2.4), "jpeg": (50, 20, 8)}  # std, px at 128 px, quality
TRAINING_RANGE = 0.15  # Fetch's obj_range and target_range: ± metres around the gripper's start
LAYOUT_MARGIN = 0.04  # level L spawns at a Chebyshev distance in (0.15 + 0.04 (L-1), 0.15 + 0.04 L]
TABLE_XY = ((1.08, 1.52), (0.43, 1.07))  # table top minus a 3 cm margin (the table is 1.3±0.25, 0.75±0.35)
BLOCK_HALF = 0.025
PARAPHRASES = {  # task: (level 1, level 2, level 3); none equals an instruction of tasks.TASKS
    "reach": (
        ("move the gripper to the red target", "bring the gripper to the red marker",
         "touch the red goal with the hand"),
        ("the red target is your goal: get the gripper there", "with the gripper, go to where the red target is",
         "your gripper should end up at the red sphere"),
        ("there is a small red ball over the table; position the end of the arm right on it",
         "ignore the rest of the scene and park the gripper on the red target",
         "we need the claw exactly where the red dot is, so move it there carefully"),
    ),
    "push": (
        ("slide the black block to the red target", "shove the dark cube onto the red marker",
         "nudge the black box to the red goal"),
        ("the black block has to end up on the red target; push it there",
         "move the black block along the table until it reaches the red target",
         "get the black cube to the red spot by pushing it"),
        ("without lifting it, slide the dark cube across the table so that it sits on the red dot",
         "there is a black block and a red target on the table; bring them together by pushing the block",
         "keep the gripper low and shove the block until it covers the red marker"),
    ),
    "pick_place": (
        ("grab the black block and put it at the red target", "lift the dark cube and set it down on the red marker",
         "take the black box and move it to the red goal"),
        ("the red target is where the black block belongs: pick it up and put it there",
         "put the black block at the red target after picking it up", "carry the black cube to the red spot"),
        ("close the fingers around the dark cube, lift it, and release it where the red ball is",
         "there is a black block on the table; hold it and bring it to the red target, even if that is in the air",
         "first grasp the black block, then move it over to the red sphere and let go there"),
    ),
}
_PATTERNS = (mujoco.mjtBuiltin.mjBUILTIN_CHECKER, mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
             mujoco.mjtBuiltin.mjBUILTIN_FLAT)  # the flat one with random dots
_RGB = int(mujoco.mjtTextureRole.mjTEXROLE_RGB)


class Perturbation:
    """One dimension at one level for one env; `reset` draws an episode's perturbation from its seed."""

    def __init__(self, dimension: str, level: int):
        check_perturbation(dimension, level)
        self.dimension, self.level = dimension, level
        self._defaults: dict[str, dict] = {}  # per task: the model values this perturbation overwrites
        self._seed, self._noise = 0, "gaussian"

    def make_sim(self, sim_class):
        """The gymnasium-robotics env; background and layout need textures or a body its XML lacks."""
        edits = {"background": _add_textures, "layout": _add_distractor}
        return _edited(sim_class, edits[self.dimension])() if self.dimension in edits else sim_class()

    def reset(self, env, seed: int) -> dict:
        """Perturb the freshly reset `env` (a FetchLanguageEnv) and return its simulator's new observation."""
        sim, level = env.sim, self.level
        rng = np.random.default_rng([seed, PERTURBATIONS.index(self.dimension)])
        self._seed = seed
        if env.current not in self._defaults:  # before the first perturbation overwrites them
            self._defaults[env.current] = _read_defaults(sim.model)
        defaults = self._defaults[env.current]
        if self.dimension == "camera":
            env.camera_poses = {
                name: (azimuth + band(rng, CAMERA_BANDS["azimuth"], level),
                       elevation + band(rng, CAMERA_BANDS["elevation"], level),
                       distance * (1.0 + band(rng, CAMERA_BANDS["distance"], level)))
                for name, (azimuth, elevation, distance) in env.default_camera_poses.items()
            }
        elif self.dimension == "robot":
            _displace_gripper(sim, rng, level)
        elif self.dimension == "language":
            env.task = env.task_description = str(rng.choice(PARAPHRASES[env.current][level - 1]))
        elif self.dimension == "light":
            _relight(sim.model, defaults, rng, level)
        elif self.dimension == "background":
            _repaint(sim.model, defaults, rng, level)
        elif self.dimension == "noise":
            self._noise = str(rng.choice(list(NOISE)))
        elif self.dimension == "layout":
            _relayout(sim, rng, level)
        return sim._get_obs()

    def corrupt(self, image: np.ndarray, camera: str, step: int) -> np.ndarray:
        """A rendered frame as the perturbed sensor delivers it (unchanged but for `noise`)."""
        if self.dimension != "noise":
            return image
        severity = NOISE[self._noise][self.level - 1]
        if self._noise == "gaussian":  # seeded per frame, so re-rendering a frame for a video gives the same pixels
            rng = np.random.default_rng([self._seed, step, CAMERA_NAMES.index(camera)])
            return np.clip(image + rng.normal(0.0, severity, image.shape), 0, 255).astype(np.uint8)
        if self._noise == "blur":
            return cv2.GaussianBlur(image, (0, 0), severity * image.shape[0] / 128)
        _, encoded = cv2.imencode(".jpg", image[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, severity])
        return np.ascontiguousarray(cv2.imdecode(encoded, cv2.IMREAD_COLOR)[..., ::-1])


# --- scene edits (compiled into the model when the env is built) ---------------------------------------


def _edited(sim_class, edit):
    class Edited(sim_class):
        def _initialize_simulation(self):
            # Upstream's MujocoRobotEnv._initialize_simulation, with the model compiled from an edited spec.
            spec = mujoco.MjSpec.from_file(self.fullpath)
            edit(spec)
            self.model = spec.compile()
            self.data = mujoco.MjData(self.model)
            self._model_names = self._utils.MujocoModelNames(self.model)
            self.model.vis.global_.offwidth = self.width
            self.model.vis.global_.offheight = self.height
            self._env_setup(initial_qpos=self.initial_qpos)
            self.initial_time = self.data.time
            self.initial_qpos = np.copy(self.data.qpos)
            self.initial_qvel = np.copy(self.data.qvel)

    return Edited


def _add_textures(spec) -> None:
    """Three patterns as materials for the floor plane (2-D textures) and the table box (cube textures).
    A renderer binds each material's texture once, when it is made: an episode switches materials, not textures."""
    for i, builtin in enumerate(_PATTERNS):
        for surface, type_, repeat in (("floor", mujoco.mjtTexture.mjTEXTURE_2D, [8.0, 8.0]),
                                       ("table", mujoco.mjtTexture.mjTEXTURE_CUBE, [1.0, 1.0])):
            spec.add_texture(name=f"perturb_{surface}_{i}", type=type_, builtin=builtin, width=64, height=64,
                             rgb1=[1.0, 1.0, 1.0], rgb2=[0.45, 0.45, 0.45], mark=mujoco.mjtMark.mjMARK_RANDOM,
                             random=0.15 if builtin == mujoco.mjtBuiltin.mjBUILTIN_FLAT else 0.0,
                             markrgb=[0.2, 0.2, 0.2])
            material = spec.add_material(name=f"perturb_{surface}_{i}", texrepeat=repeat)
            material.textures[_RGB] = f"perturb_{surface}_{i}"


def _add_distractor(spec) -> None:
    body = spec.worldbody.add_body(name="distractor0", pos=[1.1, 0.45, 0.4 + BLOCK_HALF])
    body.add_freejoint(name="distractor0:joint")
    body.add_geom(name="distractor0", type=mujoco.mjtGeom.mjGEOM_BOX, size=[BLOCK_HALF] * 3, mass=2,
                  rgba=[0.15, 0.35, 0.9, 1.0])


# --- per-episode draws ------------------------------------------------------------------------------


def _read_defaults(model) -> dict:
    def material(name):
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, name)

    surfaces = {}
    for surface in ("floor", "table"):
        default = material(f"{surface}_mat")
        surfaces[surface] = {
            "geom": int(np.flatnonzero(model.geom_matid == default)[0]), "material": default,
            "rgba": model.mat_rgba[default].copy(),
            "patterns": [material(f"perturb_{surface}_{i}") for i in range(len(_PATTERNS))],
        }
    return {
        "light": {key: getattr(model, f"light_{key}").copy() for key in ("dir", "diffuse", "ambient", "specular")},
        "headlight": {key: getattr(model.vis.headlight, key).copy() for key in ("diffuse", "ambient")},
        "surfaces": surfaces,
    }


def _relight(model, defaults: dict, rng, level: int) -> None:
    scale = 1.0 + band(rng, LIGHT_BANDS["intensity"], level)
    tilt, heading = np.radians(band(rng, LIGHT_BANDS["tilt"], level, signed=False)), rng.uniform(0, 2 * np.pi)
    hue = rng.uniform(0.0, 1.0, 3)
    tint = 1.0 - band(rng, LIGHT_BANDS["tint"], level, signed=False) * (1.0 - hue / hue.max())
    light, head = defaults["light"], defaults["headlight"]
    model.light_dir[:] = [np.sin(tilt) * np.cos(heading), np.sin(tilt) * np.sin(heading), -np.cos(tilt)]
    model.light_diffuse[:] = light["diffuse"] * scale * tint
    model.light_ambient[:] = light["ambient"] * scale * tint
    model.light_specular[:] = light["specular"] * scale
    model.vis.headlight.diffuse[:] = head["diffuse"] * scale * tint
    model.vis.headlight.ambient[:] = head["ambient"] * scale * tint


def _repaint(model, defaults: dict, rng, level: int) -> None:
    share = BACKGROUND_COLOUR[level - 1]
    for surface, textured in (("floor", level >= 2), ("table", level >= 3)):
        d = defaults["surfaces"][surface]
        material = int(rng.choice(d["patterns"])) if textured else d["material"]
        model.geom_matid[d["geom"]] = material
        model.mat_rgba[material, :3] = (1 - share) * d["rgba"][:3] + share * rng.uniform(0.05, 1.0, 3)


def _displace_gripper(sim, rng, level: int) -> None:
    """Drive the mocap target to a displaced start, up first so that the fingers clear the block, letting the arm
    settle after each move as Fetch's own setup does."""
    radius, heading = band(rng, ROBOT_BAND, level, signed=False), rng.uniform(0, 2 * np.pi)
    lift = rng.uniform(0.25, 0.5) * ROBOT_BAND[level - 1]
    at_reset = sim.data.mocap_pos[0].copy()  # the reset leaves the mocap at its XML position
    sim._utils.reset_mocap2body_xpos(sim.model, sim.data)
    start = sim.data.mocap_pos[0].copy()
    for target in (start + [0, 0, lift], start + [radius * np.cos(heading), radius * np.sin(heading), lift]):
        sim._utils.set_mocap_pos(sim.model, sim.data, "robot0:mocap", target)
        for _ in range(10):
            mujoco.mj_step(sim.model, sim.data, nstep=sim.n_substeps)
    sim.data.qvel[:] = 0.0
    # Back where the reset left it: there its green guide lines are out of view in an unperturbed frame 0, and the
    # first step snaps it onto the gripper, so frame 0 shows no lines either way.
    sim.data.mocap_pos[0] = at_reset
    mujoco.mj_forward(sim.model, sim.data)


def _outside_range(rng, centre: np.ndarray, level: int, taken: list) -> np.ndarray:
    low, high = TRAINING_RANGE + LAYOUT_MARGIN * (level - 1), TRAINING_RANGE + LAYOUT_MARGIN * level
    while True:  # the band always crosses the table along y, so this ends
        xy = centre + rng.uniform(-high, high, 2)
        on_table = all(lo <= v <= hi for v, (lo, hi) in zip(xy, TABLE_XY, strict=True))
        if np.abs(xy - centre).max() > low and on_table and all(np.linalg.norm(xy - t) > 0.08 for t in taken):
            return xy


def _relayout(sim, rng, level: int) -> None:
    """Block and target beyond the training range; the distractor somewhere inside it, clear of both."""
    centre = sim.initial_gripper_xpos[:2]
    taken = []
    if sim.has_object:
        block = sim._utils.get_joint_qpos(sim.model, sim.data, "object0:joint").copy()
        block[:2] = _outside_range(rng, centre, level, taken)
        sim._utils.set_joint_qpos(sim.model, sim.data, "object0:joint", block)
        taken.append(block[:2])
    sim.goal[:2] = _outside_range(rng, centre, level, taken)
    taken += [sim.goal[:2].copy(), centre]
    while True:
        xy = centre + rng.uniform(-TRAINING_RANGE, TRAINING_RANGE, 2)
        if all(np.linalg.norm(xy - t) > 0.08 for t in taken):
            break
    sim._utils.set_joint_qpos(sim.model, sim.data, "distractor0:joint", [*xy, 0.4 + BLOCK_HALF, 1.0, 0, 0, 0])
    mujoco.mj_forward(sim.model, sim.data)
