"""Evaluation throughput: frames per second of LeRobot's evaluation loop on the MT10 jepa_wam checkpoint, at the
render and vector env its MT10 evaluation used against the fast render's, side by side in one run.

    MUJOCO_GL=egl python -m benchmarks.eval_throughput --mt10_dir=outputs/mt10 [--task=push-v3] [--steps=100]
        [--runs=3]

Each setting runs LeRobot's own loop (`lerobot_eval.eval_policy_all`, what `lerobot-eval` runs) over one batch of
episodes from the MT10 eval seed, every episode capped at `--steps` steps, `--runs` times, timed once the envs are
built (which `lerobot-eval` does once per task, a few seconds); the policy is loaded once
(`--policy.deploy_only=true`, as evaluated); trained on a CPU without native bf16, the row's recipe gives other
weights than the record's, at the same cost a frame. push-v3 is the issue's task and one the row fails 46 times in
50, so episodes run to the cap and every setting renders the same number of frames. The settings:

- the MT10 row's: `--env.type=jepawam_metaworld` at 128 px without shadows as it rendered then (multisampling and
  MuJoCo's reflection pass on), ten asynchronous envs (`metaworld_mt10.EVAL_BATCH`);
- the fast render (reflections off, always now, and `--env.multisample=false`) at batch 10, 5, 2 (asynchronous),
  10 (synchronous, one process) and 1;
- reflections off with multisampling on, at batch 10, to show the two render changes apart.

At batch 1 (one process) a frame's time is split: MetaWorld's `step` (physics, MuJoCo's `mj_step` times its frame
skip, and the reward), its `render` (MuJoCo's render and read-back), the policy's `select_action`, and the rest
(LeRobot's loop, the processors, the vector env); each part alone bounds the frames per second at 1 / its time.
Times are wall times on this machine: run it on an idle one.
"""

import argparse
import statistics
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from lerobot_policy_jepawam.cli.quickstart import EVAL_SEED
from lerobot_policy_jepawam.policies.jepa_wam.precision import describe_cpu
from lerobot_policy_jepawam.sim.metaworld import JepaWamMetaworldEnvConfig

from .metaworld_mt10 import CHECKPOINT, RECORD, digest, read_record
from .spread import spread


@dataclass(frozen=True)
class Setting:
    name: str
    batch: int
    asynchronous: bool
    multisample: bool
    reflections: bool = False


SETTINGS = (
    Setting("MT10 row's render, 10 async envs", 10, True, multisample=True, reflections=True),
    Setting("reflections off, 10 async envs", 10, True, multisample=True),
    Setting("fast render, 10 async envs", 10, True, multisample=False),
    Setting("fast render, 5 async envs", 5, True, multisample=False),
    Setting("fast render, 2 async envs", 2, True, multisample=False),
    Setting("fast render, 10 envs in one process", 10, False, multisample=False),
    Setting("fast render, 1 env", 1, False, multisample=False),
    Setting("MT10 row's render, 1 env", 1, False, multisample=True, reflections=True),
)
PARTS = ("physics", "render", "policy")


@dataclass
class ThroughputEnvConfig(JepaWamMetaworldEnvConfig):
    """The env at a setting's reflections, its episodes capped at `cap` steps: config fields, so that the workers of
    asynchronous envs (LeRobot starts them by forkserver, so they inherit no patch of this process) get them too."""

    reflections: bool = False
    cap: int = 500

    def set_render(self, env):
        import mujoco

        env = super().set_render(env)
        env._max_episode_steps = self.cap
        env._env.mujoco_renderer._get_viewer(env._env.render_mode).scn.flags[
            mujoco.mjtRndFlag.mjRND_REFLECTION] = self.reflections
        return env


@contextmanager
def timed_parts(timers: dict | None):
    """Envs built in here, in this process, add their physics and render seconds to `timers`: a patch of this
    process's env config only, undone on exit."""
    original = ThroughputEnvConfig.set_render

    def set_render(self, env):
        env = original(self, env)
        env._env.step = timed(env._env.step, timers, "physics")
        env._env.render = timed(env._env.render, timers, "render")
        return env

    if timers is not None:
        ThroughputEnvConfig.set_render = set_render
    try:
        yield
    finally:
        ThroughputEnvConfig.set_render = original


def timed(fn, timers: dict, part: str):
    def wrapper(*args, **kwargs):
        start = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            timers[part] += time.perf_counter() - start

    return wrapper


def load(checkpoint: Path):
    """The policy and the four processors `lerobot-eval` builds for the checkpoint on the fast render."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.envs.factory import make_env_pre_post_processors
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    env_cfg = JepaWamMetaworldEnvConfig(task="push-v3")
    policy_cfg = PreTrainedConfig.from_pretrained(checkpoint)
    policy_cfg.pretrained_path, policy_cfg.deploy_only = str(checkpoint), True
    policy = make_policy(cfg=policy_cfg, env_cfg=env_cfg)
    policy.eval()
    processors = make_pre_post_processors(policy_cfg=policy_cfg, pretrained_path=str(checkpoint),
                                          preprocessor_overrides={"device_processor": {"device": "cpu"}})
    return policy, processors, make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=policy_cfg)


def run_once(setting: Setting, task: str, steps: int, loaded) -> dict:
    """One batch of episodes -> frames, seconds and, in one process, the seconds of each part."""
    import torch
    from lerobot.envs.factory import make_env
    from lerobot.scripts.lerobot_eval import eval_policy_all

    policy, (preprocessor, postprocessor), (env_pre, env_post) = loaded
    timers = dict.fromkeys(PARTS, 0.0)
    calls = 0
    select_action = policy.select_action

    def counted(batch):
        nonlocal calls
        calls += 1
        return select_action(batch)

    policy.select_action = timed(counted, timers, "policy")
    env_cfg = ThroughputEnvConfig(task=task, multisample=setting.multisample, reflections=setting.reflections,
                                  cap=steps)
    try:
        with timed_parts(None if setting.asynchronous else timers), torch.no_grad():
            envs = make_env(env_cfg, n_envs=setting.batch, use_async_envs=setting.asynchronous)
            for vec in (vec for task_envs in envs.values() for vec in task_envs.values()):
                vec.get_attr("task")  # the envs built (asynchronous ones start their workers), once per evaluation
            start = time.perf_counter()
            eval_policy_all(envs, policy, env_pre, env_post, preprocessor, postprocessor, setting.batch,
                            start_seed=EVAL_SEED)
            seconds = time.perf_counter() - start
    finally:
        policy.select_action = select_action
    if calls > steps:  # the cap did not reach the envs
        raise RuntimeError(f"{setting.name}: {calls} steps past the cap of {steps}")
    return {"frames": calls * setting.batch, "seconds": seconds} | ({} if setting.asynchronous else timers)


def table(results: dict[Setting, list[dict]]) -> list[str]:
    base = statistics.median(r["frames"] / r["seconds"] for r in results[SETTINGS[0]])
    lines = ["| setting | frames / s | against the MT10 row's | ms a frame: physics | render | policy | the rest |",
             "|---|---|---|---|---|---|---|"]
    for setting, runs in results.items():
        fps = [r["frames"] / r["seconds"] for r in runs]
        parts = ["", "", "", ""]
        if not setting.asynchronous:
            per_frame = {p: [1000 * r[p] / r["frames"] for r in runs] for p in PARTS}
            per_frame["rest"] = [1000 * r["seconds"] / r["frames"] - sum(per_frame[p][i] for p in PARTS)
                                 for i, r in enumerate(runs)]
            parts = [spread(per_frame[p]) for p in (*PARTS, "rest")]
        lines.append(f"| {setting.name} | {spread(fps)} | {statistics.median(fps) / base:.2f}x | " + " | ".join(parts)
                     + " |")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--mt10_dir", type=Path, default=Path("outputs/mt10"))
    parser.add_argument("--task", default="push-v3")
    parser.add_argument("--steps", type=int, default=100, help="each episode's cap")
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--settings", default="", help="a comma list of indices into SETTINGS (default: all)")
    args = parser.parse_args()
    checkpoint = args.mt10_dir / "jepa_wam" / CHECKPOINT
    if not (checkpoint / "model.safetensors").is_file():
        raise SystemExit(f"{checkpoint} is missing: run python -m benchmarks.metaworld_mt10 "
                         f"--output_dir={args.mt10_dir} --rows=jepa_wam first")
    # The recorded weights come back only on a CPU that trains in bf16 as the record's did; the row's recipe trained
    # in fp32 elsewhere is the same model at the same cost a frame, so its throughput stands.
    recorded = digest(checkpoint) == read_record(RECORD).get("jepa_wam", {}).get("train", {}).get("checkpoint")
    print(f"{checkpoint}: {'the recorded MT10 jepa_wam weights' if recorded else 'not the recorded weights'}")
    settings = [SETTINGS[int(i)] for i in args.settings.split(",") if i] or list(SETTINGS)
    if SETTINGS[0] not in settings:
        settings.insert(0, SETTINGS[0])  # every ratio is to it
    print(describe_cpu())
    loaded = load(checkpoint)
    run_once(settings[-1], args.task, 10, loaded)  # warm-up: kernels, caches, the first GL context
    results = {s: [] for s in settings}
    for i in range(args.runs):  # settings interleaved, so a drift in the machine's speed touches all alike
        for setting in settings:
            results[setting].append(run_once(setting, args.task, args.steps, loaded))
            print(f"run {i + 1}/{args.runs} {setting.name}: {results[setting][-1]}", flush=True)
    print(f"{args.task}, episodes capped at {args.steps} steps, {args.runs} runs (median, range):")
    print("\n".join(table(results)))


if __name__ == "__main__":
    main()
