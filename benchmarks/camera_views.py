"""How large the block and the target appear in each camera view, along noisy expert rollouts.

    PYTHONPATH=src python -m benchmarks.camera_views --task push [--front 180,-45,0.65 --side 90,-45,0.65 \\
        --lookat 1.34,0.75,0.45] [--episodes 12]

Poses are MuJoCo free-camera (azimuth, elevation, distance) around `--lookat`; left out, the env's defaults
(`sim/fetch_env.py`'s CAMERAS and LOOKAT). The scripted expert acts with the demonstrations' DART noise (0.3) for 30
steps per episode; each step renders a segmentation of every view and counts the block's and the target's pixels.
Reported: the median count per view, and the share of frames in which each is hidden (< 4 pixels: occluded or out
of frame) in one view or in both. At 96 px and 8-pixel patches a patch is 64 pixels.
"""

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np

from lerobot_policy_jepawam.sim import fetch_env
from lerobot_policy_jepawam.sim.tasks import expert_action

HIDDEN = 4  # pixels


def triple(text: str) -> tuple[float, float, float]:
    values = tuple(float(v) for v in text.split(","))
    if len(values) != 3:
        raise argparse.ArgumentTypeError(f"{text!r}: expected three comma-separated numbers")
    return values


def visible_pixels(env: fetch_env.FetchLanguageEnv, geom: int, site: int) -> np.ndarray:
    """(views, 2): the block's and the target's pixel counts in each view of the current state."""
    renderer = env._renderers[env.current]
    env.sim._render_callback()
    counts = []
    renderer.enable_segmentation_rendering()
    for pose in env.camera_poses.values():
        renderer.update_scene(env.sim.data, camera=fetch_env.free_camera(pose))
        ids, types = np.moveaxis(renderer.render(), -1, 0)
        counts.append([((ids == geom) & (types == mujoco.mjtObj.mjOBJ_GEOM)).sum(),
                       ((ids == site) & (types == mujoco.mjtObj.mjOBJ_SITE)).sum()])
    renderer.disable_segmentation_rendering()
    return np.array(counts)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", choices=["push", "pick_place"], default="push")
    parser.add_argument("--front", type=triple, default=fetch_env.CAMERAS["front"])
    parser.add_argument("--side", type=triple, default=fetch_env.CAMERAS["side"])
    parser.add_argument("--lookat", type=triple, default=fetch_env.LOOKAT)
    parser.add_argument("--image_size", type=int, default=96)
    parser.add_argument("--episodes", type=int, default=12)
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    fetch_env.LOOKAT = args.lookat
    env = fetch_env.FetchLanguageEnv(args.task, image_size=args.image_size)
    env.camera_poses = {"front": args.front, "side": args.side}
    geom = mujoco.mj_name2id(env.sim.model, mujoco.mjtObj.mjOBJ_GEOM, "object0")
    site = mujoco.mj_name2id(env.sim.model, mujoco.mjtObj.mjOBJ_SITE, "target0")
    rng = np.random.default_rng(args.seed)
    frames = []
    for episode in range(args.episodes):
        env.reset(seed=args.seed + episode)
        for _ in range(args.steps):
            frames.append(visible_pixels(env, geom, site))
            env.step(expert_action(env.privileged_state()) + rng.normal(0, 0.3, 4))
    env.close()
    counts = np.stack(frames)  # (frames, views, object)
    print(f"{args.task}, {len(counts)} frames at {args.image_size} px; front {args.front}, side {args.side}, "
          f"look-at {args.lookat}")
    for k, name in enumerate(("block", "target")):
        hidden = counts[:, :, k] < HIDDEN
        print(f"{name}: median pixels front {np.median(counts[:, 0, k]):.0f}, side {np.median(counts[:, 1, k]):.0f}; "
              f"hidden in one view {hidden.any(1).mean():.0%}, in both {hidden.all(1).mean():.0%}")


if __name__ == "__main__":
    main()
