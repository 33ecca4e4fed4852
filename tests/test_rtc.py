"""Real-time chunking: the DiT's Euler steps under LeRobot's RTC guidance, and lerobot-rollout driving the policy
against the embedded Fetch env (`support/sim_robot.py` stands where the robot would be connected)."""

import sys
import time
from pathlib import Path

import pytest
import torch
from helpers import PI05_CHUNK, jepa_config, make_batch, observation, pi05_batch, tiny_overrides
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.rtc.action_queue import ActionQueue
from lerobot.policies.rtc.configuration_rtc import RTCConfig
from lerobot.rollout.inference.rtc import RTCInferenceEngine, supports_rtc_inference
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import Tensor

from lerobot_policy_jepawam.models.representation import encode_current
from lerobot_policy_jepawam.policies.jepa_wam.modeling_jepawam import JepaWamPolicy, camera_frames
from lerobot_policy_jepawam.policies.jepa_wam.processor_jepawam import make_jepa_wam_pre_post_processors

sys.path.insert(0, str(Path(__file__).parent / "support"))
from sim_robot import FetchSimRobot

PREDICTIONS = ["velocity", "x"]
CHUNK, HORIZON, DELAY = 8, 6, 2


def _policy(make_config, prediction: str, chunk_size: int = CHUNK, **overrides) -> JepaWamPolicy:
    torch.manual_seed(0)
    return JepaWamPolicy(make_config(action_prediction=prediction, chunk_size=chunk_size, n_action_steps=4,
                                     **overrides)).eval()


def _set_rtc(policy: JepaWamPolicy, rtc: RTCConfig | None) -> None:
    """As lerobot-rollout does for `--inference.type=rtc`."""
    policy.config.rtc_config = rtc
    policy.init_rtc_processor()


@torch.no_grad()
def _plain_euler(policy: JepaWamPolicy, obs: dict, noise: Tensor) -> Tensor:
    """The chunk as the policy sampled it before RTC: x <- x + dt v(x, k dt), written out here."""
    images, _ = camera_frames(policy.config, obs)
    _, context, mask = policy.model.condition(encode_current(policy.model.encoder, images), obs["task"])
    expert, x = policy.model.action_expert, noise
    dt = 1.0 / expert.num_inference_steps
    with expert._fixed_condition(context, mask):
        for k in range(expert.num_inference_steps):
            x = x + dt * expert.velocity(x, torch.full((len(x),), k * dt), obs[OBS_STATE], context)
    return x


@pytest.mark.parametrize("prediction", PREDICTIONS)
def test_without_guidance_the_chunk_is_the_plain_euler_chunk_bit_for_bit(make_config, prediction):
    policy = _policy(make_config, prediction)
    obs = observation(make_batch(with_future=False))
    noise = torch.randn(2, CHUNK, 4, generator=torch.Generator().manual_seed(1))
    leftover = torch.randn(HORIZON, 4)
    reference = _plain_euler(policy, obs, noise)
    assert torch.equal(policy.predict_action_chunk(obs, noise=noise), reference)
    _set_rtc(policy, RTCConfig(enabled=False, execution_horizon=HORIZON))
    assert torch.equal(policy.predict_action_chunk(obs, noise=noise, inference_delay=DELAY,
                                                   prev_chunk_left_over=leftover), reference)
    _set_rtc(policy, RTCConfig(execution_horizon=HORIZON))  # on, but the first chunk has nothing to follow
    assert torch.equal(policy.predict_action_chunk(obs, noise=noise, inference_delay=0, prev_chunk_left_over=None),
                       reference)


# LeRobot's guidance is soft: its weight is capped (`max_guidance_weight`) and varies with flow time, so the delayed
# actions approach the leftover without reaching it. With 4 Euler steps, where the DiT's clean estimate ignores x
# (as the untrained tiny DiT's nearly does), the gap left is the unguided gap times: under x-prediction, 1 - dt w at
# the last step = 1 - 1/4 * 10/3 = 1/6; under velocity prediction, where every step's guidance moves the estimate,
# the product of (1 - dt w) over the steps = 1.5 * 1/6 * 1/2 * 1/6 = 1/48. Measured here: 0.166 and 0.021.
RESIDUAL_GAP = {"x": 0.2, "velocity": 0.05}


@pytest.mark.parametrize("prediction", PREDICTIONS)
def test_guided_chunk_follows_the_leftover_over_the_delay(make_config, prediction):
    policy = _policy(make_config, prediction)
    obs = observation(make_batch(batch_size=1, with_future=False))
    noise = torch.randn(1, CHUNK, 4, generator=torch.Generator().manual_seed(1))
    free = policy.predict_action_chunk(obs, noise=noise)[0]
    # A smooth plan in the normalised action space, away from what the policy would do unguided.
    leftover = torch.linspace(-0.9, 0.9, HORIZON)[:, None] * torch.tensor([1.0, -1.0, 0.5, -0.5])
    _set_rtc(policy, RTCConfig(execution_horizon=HORIZON))
    guided = policy.predict_action_chunk(obs, noise=noise, inference_delay=DELAY, prev_chunk_left_over=leftover)[0]

    free_gap = (free[:DELAY] - leftover[:DELAY]).abs().max()
    gap = (guided[:DELAY] - leftover[:DELAY]).abs().max()
    assert free_gap > 0.2 and gap <= RESIDUAL_GAP[prediction] * free_gap, (gap, free_gap)
    assert guided.shape == (CHUNK, 4) and torch.isfinite(guided).all()
    assert (guided[DELAY:HORIZON] - leftover[DELAY:]).abs().max() > 1e-2  # beyond the delay it is only pulled
    assert not torch.equal(guided[HORIZON:], free[HORIZON:])  # and still one chunk: the whole of it moves


def test_rtc_interface_and_its_refusals(make_config):
    policy = _policy(make_config, "velocity")
    assert supports_rtc_inference(policy)  # what lerobot-rollout checks before `--inference.type=rtc`
    with pytest.raises(ValueError, match=r"--inference\.rtc\.execution_horizon.*at most 8"):
        _set_rtc(policy, RTCConfig(execution_horizon=10))  # LeRobot's default, for pi05's 50-step chunks
    _set_rtc(policy, RTCConfig(execution_horizon=HORIZON))
    with pytest.raises(ValueError, match="inference_delay"):
        policy.predict_action_chunk(observation(make_batch(with_future=False)), prev_chunk_left_over=torch.zeros(6, 4))


def test_pi05_jepa_keeps_pi05s_rtc():
    from lerobot_policy_jepawam.policies.pi05_jepa.modeling_pi05jepa import PI05JepaPolicy
    from lerobot_policy_jepawam.testing.tiny import tiny_pi05

    torch.manual_seed(0)
    with tiny_pi05():
        policy = PI05JepaPolicy(jepa_config(rtc_config=RTCConfig(execution_horizon=PI05_CHUNK))).eval()
    assert supports_rtc_inference(policy) and policy.model.rtc_processor is policy.rtc_processor
    batch = {k: v[:1] for k, v in pi05_batch().items() if k != ACTION and not k.endswith(".future")}
    leftover = torch.full((PI05_CHUNK, policy.config.max_action_dim), 0.7)
    torch.manual_seed(1)
    free = policy.predict_action_chunk(batch)[0]
    torch.manual_seed(1)
    guided = policy.predict_action_chunk(batch, inference_delay=2, prev_chunk_left_over=leftover)[0]
    assert (guided[:2] - 0.7).abs().max() < (free[:2] - 0.7).abs().max()


# --- lerobot-rollout against the simulator --------------------------------------------------------------------

IMAGE = 48
# The rollout's chunk: after a merge it still holds 14 ticks of actions, 9x an inference, so one stall of a few
# inferences on a shared machine leaves the queue fed (LeRobot then drops as many actions as its slowest inference).
ROLLOUT_CHUNK = 16


def _write_checkpoint(make_config, prediction: str, root: Path) -> tuple[Path, float]:
    """A tiny JEPA-WAM for the Fetch env's features (two cameras, 10-D proprio, 4-D actions) saved with its
    processors, and its seconds per guided chunk on this machine, as the RTC loop infers them (processors
    included, median of 3 after a warm-up): guidance differentiates through the DiT, which plain sampling does not."""
    features = {f"observation.images.{cam}": PolicyFeature(FeatureType.VISUAL, (3, IMAGE, IMAGE))
                for cam in ("front", "side")}
    policy = _policy(make_config, prediction, chunk_size=ROLLOUT_CHUNK, camera_keys=list(features),
                     input_features=features | {OBS_STATE: PolicyFeature(FeatureType.STATE, (10,))},
                     output_features={ACTION: PolicyFeature(FeatureType.ACTION, (4,))})
    stats = {OBS_STATE: {"q01": -torch.ones(10), "q99": torch.ones(10)},
             ACTION: {"q01": -torch.ones(4), "q99": torch.ones(4)}}
    directory = root / prediction
    policy.save_pretrained(directory)
    pre, post = make_jepa_wam_pre_post_processors(policy.config, stats)
    for pipeline in (pre, post):
        pipeline.save_pretrained(directory)

    robot = FetchSimRobot(image_size=IMAGE)
    obs = robot.get_observation()
    robot.disconnect()
    batch = {OBS_STATE: torch.tensor([[obs[k] for k in obs if k.endswith(".pos")]]), "task": ["reach"]}
    batch |= {f"observation.images.{cam}": torch.from_numpy(obs[cam]).permute(2, 0, 1)[None] / 255
              for cam in ("front", "side")}
    _set_rtc(policy, RTCConfig(execution_horizon=HORIZON))
    leftover = torch.zeros(HORIZON, 4)
    times = []
    for _ in range(4):
        start = time.perf_counter()
        post(policy.predict_action_chunk(pre(dict(batch)), inference_delay=DELAY, prev_chunk_left_over=leftover))
        times.append(time.perf_counter() - start)
    return directory, sorted(times[1:])[1]


def _rollout(monkeypatch, checkpoint: Path, *args: str) -> tuple[dict, FetchSimRobot]:
    """`lerobot-rollout --policy.path=... --policy.deploy_only=true ...` in-process, the sim in the robot's place."""
    from lerobot.rollout import context
    from lerobot.scripts import lerobot_rollout

    robot = FetchSimRobot(image_size=IMAGE)
    built = {}

    def build(*a, **kw):
        built["ctx"] = ctx = build_rollout_context(*a, **kw)
        return ctx

    build_rollout_context = lerobot_rollout.build_rollout_context
    monkeypatch.setattr(context, "make_robot_from_config", lambda cfg: robot)
    monkeypatch.setattr(lerobot_rollout, "build_rollout_context", build)
    monkeypatch.setattr(sys, "argv", [
        "lerobot-rollout", f"--policy.path={checkpoint}", "--policy.deploy_only=true", "--policy.device=cpu",
        "--robot.type=so100_follower", "--robot.port=/dev/null", "--task=reach the red target with the gripper",
        "--play_sounds=false", "--return_to_initial_position=false", *args,
    ])
    lerobot_rollout.main()
    return built["ctx"], robot


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory, backbones):
    from lerobot_policy_jepawam.policies.jepa_wam.configuration_jepawam import JepaWamConfig

    def make_config(**overrides):  # the module-scoped twin of the `make_config` fixture
        return JepaWamConfig(**(tiny_overrides(backbones) | dict(device="cpu", push_to_hub=False) | overrides))

    root = tmp_path_factory.mktemp("rtc_checkpoints")
    return {prediction: _write_checkpoint(make_config, prediction, root) for prediction in PREDICTIONS}


TICKS = 200
STALL = 5  # ticks; one inference spans ~1.5


@pytest.mark.parametrize("prediction", PREDICTIONS)
def test_rollout_rtc_engine_keeps_its_queue_fed_against_the_sim(monkeypatch, checkpoints, prediction):
    """200 control ticks of `lerobot-rollout --inference.type=rtc`: the engine's background thread infers chunk
    after chunk, each guided by the previous one's leftover, and the control loop never finds the queue empty once
    the first chunk is in. The control rate comes from the policy's measured latency (this machine's load varies it
    severalfold): one inference spans ~1.5 ticks, and a merged chunk holds 14 more ticks of actions.

    A tick may still find the queue empty when the machine stalls the engine's thread for longer than those 14 ticks
    (CI's other test worker shares its two cores). Such a tick is the machine's, not the engine's: the cycle in
    flight, or the one just merged, has then run for at least `STALL` ticks, several times one inference. Any other
    empty tick means the engine let the queue drain before inferring again, and fails."""
    checkpoint, latency = checkpoints[prediction]
    fps = min(25.0, 1.5 / latency)  # the env's own rate at most
    calls, empty, stalled, ticks, cycle = [], [], [], [], {}
    original_get, original_predict = RTCInferenceEngine.get_action, JepaWamPolicy.predict_action_chunk
    original_left_over, original_merge = ActionQueue.get_left_over, ActionQueue.merge

    def get_left_over(queue):  # the engine's cycle begins: leftover, observation, inference, merge
        cycle["since"] = time.perf_counter()
        return original_left_over(queue)

    def merge(queue, *args, **kwargs):
        original_merge(queue, *args, **kwargs)
        cycle["last"] = (time.perf_counter() - cycle.pop("since")) * fps

    def get_action(engine, frame):
        action = original_get(engine, frame)
        ticks.append(action)
        if action is None and any(a is not None for a in ticks):
            now = time.perf_counter()
            in_flight = (now - cycle.get("since", now)) * fps
            late = max(in_flight, cycle.get("last", 0))  # a stalled cycle's chunk arrives spent; the next refills
            (stalled if late >= STALL else empty).append((len(ticks), round(late, 1)))
        return action

    def predict(policy, batch, noise=None, **rtc):
        calls.append(rtc)
        return original_predict(policy, batch, noise, **rtc)

    monkeypatch.setattr(RTCInferenceEngine, "get_action", get_action)
    monkeypatch.setattr(JepaWamPolicy, "predict_action_chunk", predict)
    monkeypatch.setattr(ActionQueue, "get_left_over", get_left_over)
    monkeypatch.setattr(ActionQueue, "merge", merge)
    rtc = ("--inference.type=rtc", f"--inference.rtc.execution_horizon={HORIZON}")
    ctx, robot = _rollout(monkeypatch, checkpoint, *rtc, f"--fps={fps:.3f}", f"--duration={TICKS / fps:.3f}")

    assert isinstance(ctx.policy.inference, RTCInferenceEngine) and ctx.policy.policy.config.deploy_only
    assert len(robot.sent) >= TICKS // 2 and all(torch.isfinite(torch.as_tensor(a)).all() for a in robot.sent)
    guided = [c for c in calls if c.get("prev_chunk_left_over") is not None]
    assert len(guided) >= 10 and max(c["inference_delay"] for c in guided) >= 1
    assert not empty, (f"the action queue ran dry at (tick, ticks its latest cycle ran) {empty[:10]} "
                       f"(latency {latency * 1e3:.0f} ms, {fps:.1f} Hz; stalls excused: {stalled[:10]})")


def test_rollout_sync_command_builds_the_plugin_policy_and_processors(monkeypatch, checkpoints):
    from lerobot.rollout.inference.sync import SyncInferenceEngine

    ctx, robot = _rollout(monkeypatch, checkpoints["velocity"][0], "--fps=20", "--duration=1")
    policy = ctx.policy.policy
    assert isinstance(policy, JepaWamPolicy) and policy.config.deploy_only and not policy.training
    assert isinstance(ctx.policy.inference, SyncInferenceEngine)
    assert [type(s).__name__ for s in ctx.policy.postprocessor.steps][0] == "UnnormalizerProcessorStep"
    assert len(robot.sent) >= 1
