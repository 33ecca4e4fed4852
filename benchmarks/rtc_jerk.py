"""Action jerk at chunk boundaries with and without real-time chunking (RTC), on the embedded Fetch env.

    PYTHONPATH=src python -m benchmarks.rtc_jerk --checkpoint outputs/.../pretrained_model --task reach
    PYTHONPATH=src python -m benchmarks.rtc_jerk            # an untrained `preset=tiny` policy written on the fly

Each seed runs one episode per schedule, all from the same env seed and noise seed:
- sync: lerobot-eval's `select_action`: execute `n_action_steps`, then the robot waits for the next chunk;
- async: lerobot-rollout's RTC engine with guidance off: while a chunk is inferred the robot executes `--delay`
  more queued actions, the new chunk less its first `--delay` actions replaces the queue, and the next inference
  starts at once (the engine re-plans whenever the queue is under its threshold of 30, longer than any chunk here);
- rtc: the same, each chunk guided by the queue's leftover (padded to `--horizon`, as the engine pads it).
The schedule runs in lock-step, with the latency fixed at `--delay` control ticks, so that a run is deterministic
and does not depend on this machine's speed. The queue is LeRobot's `ActionQueue`. Printed: mean |Δ²a| of the
executed actions (env units) at the two ticks around each chunk switch and at every other tick; at each switch,
how far the new chunk's first executed action lies from the one the old chunk had planned for that tick; the
median over seeds and the spread (min-max); and the episodes' success.
"""

import argparse
import logging
import os
import statistics
import tempfile
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.rtc import ActionQueue
from lerobot.policies.rtc.configuration_rtc import RTCConfig
from lerobot.rollout.inference.rtc import _normalize_prev_actions_length
from lerobot.utils.constants import ACTION, OBS_STATE

from lerobot_policy_jepawam.policies.jepa_wam.configuration_jepawam import JepaWamConfig
from lerobot_policy_jepawam.policies.jepa_wam.modeling_jepawam import JepaWamPolicy
from lerobot_policy_jepawam.policies.jepa_wam.processor_jepawam import make_jepa_wam_pre_post_processors
from lerobot_policy_jepawam.sim.fetch_env import FetchLanguageEnv
from lerobot_policy_jepawam.sim.tasks import CAMERA_NAMES, STATE_DIM
from lerobot_policy_jepawam.testing.tiny import write_tiny_qwen

SCHEDULES = ("sync", "async", "rtc")


def untrained_tiny(directory: Path, prediction: str) -> tuple[JepaWamPolicy, tuple]:
    """The quickstart's `preset=tiny` policy with random weights, the Fetch features, and actions/state normalised
    from [-1, 1]."""
    size = 96  # vit_tiny_96
    features = {f"observation.images.{cam}": PolicyFeature(FeatureType.VISUAL, (3, size, size)) for cam in CAMERA_NAMES}
    config = JepaWamConfig(preset="tiny", qwen_model=str(write_tiny_qwen(directory / "qwen", init_std=0.3)),
                           device="cpu", push_to_hub=False, action_prediction=prediction,
                           input_features=features | {OBS_STATE: PolicyFeature(FeatureType.STATE, (STATE_DIM,))},
                           output_features={ACTION: PolicyFeature(FeatureType.ACTION, (4,))})
    torch.manual_seed(0)
    stats = {OBS_STATE: {"q01": -torch.ones(STATE_DIM), "q99": torch.ones(STATE_DIM)},
             ACTION: {"q01": -torch.ones(4), "q99": torch.ones(4)}}
    policy = JepaWamPolicy(config)
    return policy, make_jepa_wam_pre_post_processors(config, stats)


def trained(checkpoint: str) -> tuple[JepaWamPolicy, tuple]:
    from lerobot.policies.factory import make_pre_post_processors

    policy = JepaWamPolicy.from_pretrained(checkpoint)
    return policy, make_pre_post_processors(policy.config, pretrained_path=checkpoint)


def frame(obs: dict, task: str) -> dict:
    batch = {f"observation.images.{cam}": torch.from_numpy(img).permute(2, 0, 1)[None].float() / 255
             for cam, img in obs["pixels"].items()}
    return batch | {OBS_STATE: torch.from_numpy(obs["agent_pos"]).float()[None], "task": [task]}


def episode(policy, pre, post, schedule: str, task: str, seed: int, delay: int, horizon: int) -> tuple:
    """Executed actions (T, 4); the ticks where a new chunk's first action runs; the mean |a - a'| there between the
    new chunk's action and the one the old chunk had planned for that tick; whether the episode succeeded."""
    guided = schedule == "rtc"
    policy.config.rtc_config = RTCConfig(enabled=guided, execution_horizon=horizon)
    policy.init_rtc_processor()
    delay = 0 if schedule == "sync" else delay
    execute = policy.config.n_action_steps if schedule == "sync" else delay
    env = FetchLanguageEnv(task, image_size=policy.config.input_features[policy.config.camera_keys[0]].shape[-1])
    obs, _ = env.reset(seed=seed)
    torch.manual_seed(seed)
    queue, executed, switches, gaps, success = ActionQueue(RTCConfig(execution_horizon=horizon)), [], [], [], False

    def act() -> bool:
        """One control tick (the robot idles while the queue is empty); False once the episode is over."""
        nonlocal obs, success
        action = queue.get()
        if action is not None:
            obs, _, _, _, info = env.step(action.numpy())
            executed.append(action.numpy())
            success |= bool(info["is_success"])
        return len(executed) < env._max_episode_steps

    running = True
    while running:
        index = queue.get_action_index()
        leftover = queue.get_left_over()
        leftover = _normalize_prev_actions_length(leftover, horizon) if guided and leftover is not None else None
        chunk = policy.predict_action_chunk(pre(frame(obs, env.task)), inference_delay=delay,
                                            prev_chunk_left_over=leftover)
        processed = post(chunk)
        for _ in range(delay):  # the robot goes on with the old chunk while this one is inferred
            running = running and act()
        planned = queue.get_processed_left_over()  # what the old chunk would have executed next
        queue.merge(chunk[0], processed[0], delay, index)
        if planned is not None and len(planned) and queue.qsize():
            gaps.append(float((queue.get_processed_left_over()[0] - planned[0]).abs().mean()))
        switches.append(len(executed))
        for _ in range(execute - delay):
            running = running and act()
    env.close()
    return np.stack(executed), switches, float(np.mean(gaps)), success


def jerk(actions: np.ndarray, switches: list[int]) -> tuple[float, float]:
    """Mean |Δ²a| at the ticks either side of a chunk switch, and at every other tick (NaN where every tick is
    beside a switch, as when chunks switch every 2 ticks)."""
    second = np.abs(actions[2:] - 2 * actions[1:-1] + actions[:-2]).mean(axis=1)  # centred at ticks 1..T-2
    at_switch = {t - 1 for s in switches for t in (s - 1, s) if 1 <= t <= len(actions) - 2}
    boundary = [second[i] for i in sorted(at_switch)]
    inner = [second[i] for i in range(len(second)) if i not in at_switch]
    return float(np.mean(boundary)), float(np.mean(inner)) if inner else float("nan")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", help="a jepa_wam pretrained_model directory; default: untrained preset=tiny")
    parser.add_argument("--task", default="reach")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--delay", type=int, default=2, help="inference latency, in control ticks")
    parser.add_argument("--horizon", type=int, default=6, help="RTC execution_horizon")
    parser.add_argument("--schedules", nargs="+", choices=SCHEDULES, default=list(SCHEDULES))
    parser.add_argument("--action_prediction", default="velocity", help="of the untrained policy: velocity or x")
    args = parser.parse_args(argv)
    logging.getLogger("lerobot.policies.rtc.action_queue").setLevel(logging.ERROR)  # the first chunk's delay
    torch.set_num_threads(min(2, os.cpu_count() or 1))

    with tempfile.TemporaryDirectory() as tmp:
        policy, (pre, post) = (trained(args.checkpoint) if args.checkpoint
                                else untrained_tiny(Path(tmp), args.action_prediction))
        policy.eval()
        print(f"{'trained ' + args.checkpoint if args.checkpoint else 'untrained preset=tiny'}: chunk "
              f"{policy.config.chunk_size}, n_action_steps {policy.config.n_action_steps}, "
              f"{policy.config.action_prediction}-prediction; task {args.task}, delay {args.delay}, "
              f"horizon {args.horizon}, seeds {args.seeds}")
        print(f"{'schedule':<8} {'|Δ²a| at chunk switches':>24} {'|Δ²a| elsewhere':>20} {'|a - planned a|':>24} "
              f"{'success':>8}")
        for schedule in args.schedules:
            runs = [episode(policy, pre, post, schedule, args.task, seed, args.delay, args.horizon)
                    for seed in args.seeds]
            boundary, inner = zip(*(jerk(actions, switches) for actions, switches, *_ in runs))
            print(f"{schedule:<8} {_spread(boundary):>24} {_spread(inner):>20} {_spread([r[2] for r in runs]):>24} "
                  f"{sum(r[3] for r in runs):>6}/{len(runs)}")


def _spread(values) -> str:
    if any(np.isnan(values)):
        return "-"
    return f"{statistics.median(values):.3f} ({min(values):.3f}-{max(values):.3f})"


if __name__ == "__main__":
    main()
