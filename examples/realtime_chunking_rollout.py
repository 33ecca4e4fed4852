"""Roll a policy out in a simulator with real-time chunking (RTC), as `lerobot-rollout --inference.type=rtc` runs it on
a robot: the next chunk is inferred while the current one executes, and is guided to continue it.

    python examples/realtime_chunking_rollout.py --policy.path=outputs/jepa_wam_mt10/checkpoints/last/pretrained_model \
        --env.type=metaworld --env.task=push-v3 --inference_delay=4 --rtc.execution_horizon=10

A simulator waits for the policy, a robot does not: here an inference spans `--inference_delay` control ticks (latency
times fps), in which the env executes the current chunk's next actions; the new chunk then replaces the rest of
LeRobot's RTC action queue, at most `n_action_steps` ticks after the last. Writes <output_dir>/rtc_rollout.json: per
episode, success and each chunk's gap, how far its first actions strayed from those executed while it was inferred
(normalised units; an unguided chunk strays as far as a fresh sample).
"""

import json
from dataclasses import dataclass, field

import numpy as np
from lerobot.configs.eval import EvalPipelineConfig
from lerobot.envs.configs import EnvConfig, MetaworldEnv
from lerobot.envs.factory import make_env, make_env_pre_post_processors
from lerobot.envs.utils import NEW_ROLLOUT_OPTION, preprocess_observation
from lerobot.policies.factory import make_policy, make_pre_post_processors
from lerobot.policies.rtc import ActionQueue, RTCConfig
from lerobot.utils.constants import ACTION

from lerobot_policy_jepawam.cli.common import parse


@dataclass
class RTCRolloutConfig(EvalPipelineConfig):
    env: EnvConfig = field(default_factory=lambda: MetaworldEnv(task="push-v3"))
    rtc: RTCConfig = field(default_factory=RTCConfig)  # LeRobot's: guidance weight and schedule, execution horizon
    inference_delay: int = 4  # control ticks one inference spans: ~50 ms on a GPU at MetaWorld's 80 fps


def episode(env, policy, infer, cfg: RTCRolloutConfig, seed: int) -> dict:
    queue, delay, gaps, ticks, success, done = ActionQueue(cfg.rtc), cfg.inference_delay, [], 0, False, False
    limit = env.call("_max_episode_steps")[0]
    policy.reset()
    obs, _ = env.reset(seed=[seed], options={NEW_ROLLOUT_OPTION: True})

    def execute(n: int) -> None:  # the robot's side: the queue's next actions, one per control tick
        nonlocal obs, ticks, success, done
        for _ in range(n):
            if done or (action := queue.get()) is None:
                return
            obs, _, terminated, truncated, info = env.step(action[None].cpu().numpy())
            ticks += 1
            success = success or bool(np.any(info.get("final_info", info).get("is_success", False)))
            done = bool(terminated[0] or truncated[0]) or ticks >= limit

    while not done:
        before, leftover = queue.get_action_index(), queue.get_left_over()
        chunk, processed = infer(obs, inference_delay=delay, prev_chunk_left_over=leftover)
        execute(delay if leftover is not None else 0)  # while it infers; the first chunk is waited for
        if executed := queue.get_action_index() - before:
            gaps.append(float((chunk[:executed] - leftover[:executed]).abs().max()))
        queue.merge(chunk, processed, executed, before)
        # The next chunk must land while this one still holds the actions executed during its inference (RTC uses them).
        execute(min(policy.config.n_action_steps, policy.config.chunk_size - delay) - delay)
    print(f"episode (seed {seed}): success {success} after {ticks} ticks, gap at most {max(gaps, default=0):.3f}")
    return {"success": success, "ticks": ticks, "prefix_gaps": gaps}


def main() -> dict:
    cfg = parse(RTCRolloutConfig)
    cfg.policy.rtc_config = cfg.rtc  # the policy builds LeRobot's RTC processor from it (and checks the horizon)
    policy = make_policy(cfg.policy, env_cfg=cfg.env, rename_map=cfg.rename_map).eval()
    preprocessor, postprocessor = make_pre_post_processors(cfg.policy, pretrained_path=cfg.policy.pretrained_path,
        preprocessor_overrides={"device_processor": {"device": str(policy.config.device)},
                                "rename_observations_processor": {"rename_map": cfg.rename_map}})
    env_preprocessor, env_postprocessor = make_env_pre_post_processors(cfg.env, cfg.policy)
    results, seeds = {}, range(cfg.seed, cfg.seed + cfg.eval.n_episodes)
    for group, envs in make_env(cfg.env, n_envs=1).items():
        for task_id, env in envs.items():
            def infer(obs, **rtc):  # -> the chunk as sampled (what RTC compares) and as the env takes it
                batch = preprocess_observation(obs) | {"task": list(env.call("task_description"))}
                chunk = policy.predict_action_chunk(preprocessor(env_preprocessor(batch)), **rtc)
                return chunk[0], env_postprocessor({ACTION: postprocessor(chunk)[0]})[ACTION]

            results[f"{group}/{task_id}"] = [episode(env, policy, infer, cfg, seed) for seed in seeds]
            env.close()
    cfg.output_dir.mkdir(parents=True, exist_ok=True)
    (cfg.output_dir / "rtc_rollout.json").write_text(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main()
