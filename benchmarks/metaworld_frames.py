"""The fast MetaWorld render's frames against the renders it leaves out, frame for frame on every v3 task.

    python -m benchmarks.metaworld_frames [--tasks=all] [--record=docs/metaworld_frames.json]

For each task one expert episode (LeRobot's env, reset seed 0, up to its 500 steps, ending on success) is rendered
by several envs at once, stepped with the same actions, and every frame is compared:
- `--env.type=jepawam_metaworld` at 128 px without shadows (the fast render, reflections off) against the same
  render with reflections on: any frame that differs is a view that shows a reflection, which the fast render may
  not drop there;
- the same render without multisampling (`--env.multisample=false`): its mean change per pixel and channel;
- `--env.type=jepawam_metaworld --env.image_size=480 --env.shadow_size=4096` against LeRobot's stock env
  (`--env.type=metaworld`, unchanged): identical frames make it LeRobot's render without the reflection pass.
Each task joins the record as it finishes, so the command resumes. Frames are compared, not timed: the load of the
machine changes no pixel.

    python -m benchmarks.metaworld_frames --time [--task=push-v3] [--runs=3]

times one frame of each render instead (an env at a time, 150 frames after 10, the median and spread of `--runs`),
on an idle machine.
"""

import argparse
import json
from pathlib import Path

import numpy as np

from lerobot_policy_jepawam.data.files import write_atomically
from lerobot_policy_jepawam.sim.rendering import headless

RECORD = Path("docs/metaworld_frames.json")


def _viewer(env):
    """The env's offscreen viewer, its GL context made current: gymnasium makes a viewer's context current only where
    one renderer holds several, so in a process with several envs each would draw in the last one made."""
    env._ensure_env()
    viewer = env._env.mujoco_renderer._get_viewer(env._env.render_mode)
    viewer.make_context_current()
    return viewer


def _reflections(env, on: bool):
    import mujoco

    _viewer(env).scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = on
    return env


def _reset(env) -> np.ndarray:
    _viewer(env)
    return env.reset(seed=0)[0]["pixels"]


def _step(env, action: np.ndarray):
    _viewer(env)
    return env.step(action)


def compare(task: str) -> dict:
    """One expert episode of `task` through every render -> what differs between them."""
    from lerobot_policy_jepawam.sim.metaworld import JepaWamMetaworldEnvConfig
    from lerobot_policy_jepawam.sim.metaworld_demos import ExpertView

    fast = JepaWamMetaworldEnvConfig(task=task)
    stock_size = JepaWamMetaworldEnvConfig(task=task, image_size=480, shadow_size=4096)
    envs = {
        "fast": fast.set_render(ExpertView(task=task, **fast.gym_kwargs)),
        "fast_reflections": _reflections(fast.set_render(ExpertView(task=task, **fast.gym_kwargs)), True),
        "fast_no_multisample": JepaWamMetaworldEnvConfig(task=task, multisample=False).set_render(
            ExpertView(task=task, **fast.gym_kwargs)),
        "stock_size": stock_size.set_render(ExpertView(task=task, **stock_size.gym_kwargs)),
        "lerobot_stock": ExpertView(task=task, **stock_size.gym_kwargs),
    }
    try:
        frames = {name: _reset(env) for name, env in envs.items()}
        reflection_diff = stock_diff = 0
        multisample_change, steps = [], 0
        while True:
            reflection_diff = max(reflection_diff, _max_diff(frames["fast"], frames["fast_reflections"]))
            stock_diff = max(stock_diff, _max_diff(frames["stock_size"], frames["lerobot_stock"]))
            multisample_change.append(np.abs(frames["fast"].astype(np.int16) - frames["fast_no_multisample"]).mean())
            expert = envs["fast"]
            action = np.clip(expert.expert_policy.get_action(expert.raw_obs), -1.0, 1.0)
            results = {name: _step(env, action) for name, env in envs.items()}
            frames = {name: result[0]["pixels"] for name, result in results.items()}
            steps += 1
            _, _, terminated, truncated, info = results["fast"]
            if terminated or truncated or info["is_success"]:
                break
    finally:
        for env in envs.values():
            env.close()
    return {"frames": steps, "reflections_max_diff": reflection_diff, "stock_max_diff": stock_diff,
            "multisample_mean_change": round(float(np.mean(multisample_change)), 3)}


def _max_diff(a: np.ndarray, b: np.ndarray) -> int:
    return int(np.abs(a.astype(np.int16) - b).max())


def table(record: dict) -> str:
    rows = ["| task | frames | reflections on vs off (max of 255) | stock size vs LeRobot's stock (max) | "
            "multisampling off (mean change of 255) |", "|---|---|---|---|---|"]
    for task, r in sorted(record.items()):
        rows.append(f"| {task} | {r['frames']} | {r['reflections_max_diff']} | {r['stock_max_diff']} | "
                    f"{r['multisample_mean_change']:.2f} |")
    reflecting = sorted(t for t, r in record.items() if r["reflections_max_diff"])
    changes = [r["multisample_mean_change"] for r in record.values()]
    rows.append(f"\n{len(record)} tasks, {sum(r['frames'] for r in record.values())} frames; reflections visible on "
                f"{reflecting or 'none'}; stock frames differ on "
                f"{sorted(t for t, r in record.items() if r['stock_max_diff']) or 'none'}; multisampling off changes "
                f"{min(changes):.2f}-{max(changes):.2f} of 255 per pixel and channel (median {np.median(changes):.2f})")
    return "\n".join(rows)


RENDERS = {  # name: (image_size, shadow_size, reflections, multisample)
    "128 px, as before": (128, 0, True, True), "128 px, reflections off": (128, 0, False, True),
    "128 px, reflections and multisampling off": (128, 0, False, False),
    "480 px + 4096² shadows, as before (LeRobot's)": (480, 4096, True, True),
    "480 px + 4096² shadows, reflections off": (480, 4096, False, True),
    "480 px + 4096² shadows, reflections and multisampling off": (480, 4096, False, False),
}


def _time_one(task: str, size: int, shadows: int, reflections: bool, multisample: bool) -> float:
    """Milliseconds per frame of one render, in a process of its own (a closed env's GL context takes the next
    env's frames with it)."""
    import time

    from lerobot_policy_jepawam.sim.metaworld import JepaWamMetaworldEnvConfig
    from lerobot_policy_jepawam.sim.metaworld_demos import ExpertView

    headless()
    config = JepaWamMetaworldEnvConfig(task=task, image_size=size, shadow_size=shadows, multisample=multisample)
    env = _reflections(config.set_render(ExpertView(task=task, **config.gym_kwargs)), reflections)
    env.reset(seed=0)
    for _ in range(10):
        env.render()
    start = time.perf_counter()
    for _ in range(150):
        frame = env.render()
    assert frame.mean() > 0, "a black frame: the render did not draw"
    return (time.perf_counter() - start) / 150 * 1000


def time_renders(task: str, runs: int) -> list[str]:
    """Milliseconds per frame of each of `RENDERS` on `task`'s first scene, each run in a fresh process."""
    import multiprocessing
    import statistics
    from concurrent.futures import ProcessPoolExecutor

    from lerobot_policy_jepawam.policies.jepa_wam.precision import describe_cpu

    lines = [f"{task}, one frame (`env.render()`), median [min-max] of {runs} processes, 150 frames each after 10; "
             f"{describe_cpu()}", "", "| render | ms a frame | against as before |", "|---|---|---|"]
    medians = {}
    for name, settings in RENDERS.items():
        times = []
        for _ in range(runs):
            with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
                times.append(pool.submit(_time_one, task, *settings).result())
        medians[name] = statistics.median(times)
        before = medians[next(n for n in RENDERS if n.startswith(name.split(",")[0]))]
        lines.append(f"| {name} | {medians[name]:.1f} [{min(times):.1f}-{max(times):.1f}] | "
                     f"{medians[name] / before:.2f}x |")
    return lines


def main() -> None:
    from lerobot.envs.metaworld import TASK_DESCRIPTIONS
    from tqdm import tqdm

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", default="all", help="a comma list of v3 tasks, or all fifty")
    parser.add_argument("--record", type=Path, default=RECORD)
    parser.add_argument("--time", action="store_true", help="time each render instead of comparing frames")
    parser.add_argument("--task", default="push-v3", help="with --time: the task whose scene is rendered")
    parser.add_argument("--runs", type=int, default=3, help="with --time: runs per render")
    args = parser.parse_args()
    headless()
    if args.time:
        print("\n".join(time_renders(args.task, args.runs)))
        return
    tasks = sorted(TASK_DESCRIPTIONS) if args.tasks == "all" else args.tasks.split(",")
    record = json.loads(args.record.read_text()) if args.record.is_file() else {}
    for task in tqdm([t for t in tasks if t not in record], desc="tasks", unit="task"):
        record[task] = compare(task)
        write_atomically(args.record, lambda tmp: tmp.write_text(json.dumps(record, indent=1, sort_keys=True)))
    print(table({t: record[t] for t in tasks}))


if __name__ == "__main__":
    main()
