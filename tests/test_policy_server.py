"""LeRobot's async inference, on loopback: `jepawam-policy-server` serves the committed tiny jepa_wam checkpoint and a
toy pi05_jepa to LeRobot's own RobotClient, which sends a robot's observations and performs the action chunks that
come back.

LeRobot's async-inference modules set up logging, into `./logs`, when imported, so the tests import them from their
own temporary directory."""

import contextlib
import os
import pickle  # nosec: the server's own wire format
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import grpc
import numpy as np
import pytest
import torch
from helpers import ACTION_DIM, CAMERAS, IMAGE_SIZE, STATE_DIM, SUPPORT, TASKS, _free_port

JEPA_WAM_CHECKPOINT = Path(__file__).parent / "artifacts" / "checkpoint_v0_1"
# `jepawam-policy-server`, with pi05 built at toy size (tests/support/tiny_pi05_backbones).
SERVER = [sys.executable, "-c",
          "import tiny_pi05_backbones; from lerobot_policy_jepawam.cli.policy_server import main; main()"]
CHUNK = 4  # both checkpoints' chunk_size


class TinyRobot:
    """Stands where a robot would be connected, with both checkpoints' cameras, 6-D state and 4-D action."""

    def __init__(self):
        self.rng = np.random.default_rng(0)
        self.performed: list[dict] = []

    @property
    def observation_features(self) -> dict:
        cameras = {cam.removeprefix("observation.images."): (IMAGE_SIZE, IMAGE_SIZE, 3) for cam in CAMERAS}
        return {f"joint{i}.pos": float for i in range(STATE_DIM)} | cameras

    @property
    def action_features(self) -> dict:
        return {f"motor{i}.pos": float for i in range(ACTION_DIM)}

    def connect(self) -> None:
        pass

    def disconnect(self) -> None:
        pass

    def get_observation(self) -> dict:
        obs = {}
        for name, feature in self.observation_features.items():
            obs[name] = float(self.rng.normal()) if feature is float else self.rng.integers(0, 256, feature, np.uint8)
        return obs

    def send_action(self, action: dict) -> dict:
        self.performed.append(action)
        return action


@pytest.fixture(scope="module")
def server(tmp_path_factory) -> SimpleNamespace:
    root, port = tmp_path_factory.mktemp("server"), _free_port()
    log = root / "server.log"
    cmd = [*SERVER, "--host=127.0.0.1", f"--port={port}", "--fps=30", "--inference_latency=0",
           "--obs_queue_timeout=1"]
    pythonpath = os.pathsep.join(filter(None, [str(SUPPORT), os.environ.get("PYTHONPATH")]))
    with log.open("w") as out:
        proc = subprocess.Popen(cmd, cwd=root, stdout=out, stderr=subprocess.STDOUT,
                                env=os.environ | {"PYTHONPATH": pythonpath})
    try:
        yield SimpleNamespace(address=_listening(proc, f"127.0.0.1:{port}", log), log=log)
    finally:
        proc.terminate()
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=10)
        proc.kill()
        proc.wait()


def _listening(proc: subprocess.Popen, address: str, log: Path, bound_s: float = 300) -> str:
    """The address once the server accepts connections. Its imports alone take minutes on a crowded machine."""
    deadline = time.monotonic() + bound_s
    with grpc.insecure_channel(address) as channel:
        ready = grpc.channel_ready_future(channel)
        while proc.poll() is None and time.monotonic() < deadline:
            with contextlib.suppress(grpc.FutureTimeoutError):
                ready.result(timeout=1)
                return address
    pytest.fail(f"the server {'exited' if proc.poll() is not None else f'did not listen within {bound_s} s'}:\n"
                f"{log.read_text()[-3000:]}")


def _tiny_pi05_jepa_checkpoint(directory: Path) -> Path:
    """A toy-size pi05_jepa saved as lerobot-train saves it: policy and both processors."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.utils.constants import ACTION, OBS_STATE

    from lerobot_policy_jepawam.policies.pi05_jepa.configuration_pi05jepa import PI05JepaConfig
    from lerobot_policy_jepawam.policies.pi05_jepa.modeling_pi05jepa import PI05JepaPolicy
    from lerobot_policy_jepawam.policies.pi05_jepa.processor_pi05jepa import make_pi05_jepa_pre_post_processors
    from lerobot_policy_jepawam.testing.tiny import tiny_pi05, write_tiny_paligemma_tokenizer

    tokenizer = write_tiny_paligemma_tokenizer(directory / "tokenizer", corpus=TASKS)
    config = PI05JepaConfig(
        input_features={**{cam: PolicyFeature(FeatureType.VISUAL, (3, 32, 32)) for cam in CAMERAS},
                        OBS_STATE: PolicyFeature(FeatureType.STATE, (STATE_DIM,))},
        output_features={ACTION: PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
        device="cpu", push_to_hub=False, chunk_size=CHUNK, n_action_steps=2, image_resolution=(32, 32),
        num_future_tokens=4, vjepa_teacher_preset="vit_tiny", tokenizer_name=str(tokenizer),
        tokenizer_max_length=48)
    torch.manual_seed(0)
    with tiny_pi05():
        PI05JepaPolicy(config).save_pretrained(directory)
    stats = {key: {"q01": -torch.ones(dim), "q99": torch.ones(dim)} for key, dim in
             ((OBS_STATE, STATE_DIM), (ACTION, ACTION_DIM))}
    for pipeline in make_pi05_jepa_pre_post_processors(config, dataset_stats=stats):
        pipeline.save_pretrained(directory)
    return directory


def _client(monkeypatch, robot: TinyRobot, policy_type: str, checkpoint: Path, address: str):
    from lerobot.async_inference import robot_client
    from lerobot.async_inference.configs import RobotClientConfig

    monkeypatch.setattr(robot_client, "make_robot_from_config", lambda _: robot)
    config = RobotClientConfig(policy_type=policy_type, pretrained_name_or_path=str(checkpoint), robot=None,
                               actions_per_chunk=CHUNK, task=TASKS[0], server_address=address)
    return robot_client.RobotClient(config)


@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.parametrize("policy_type", ["jepa_wam", "pi05_jepa"])
def test_lerobots_robot_client_gets_action_chunks_from_our_server(server, policy_type, tmp_path, monkeypatch):
    checkpoint = JEPA_WAM_CHECKPOINT if policy_type == "jepa_wam" else _tiny_pi05_jepa_checkpoint(tmp_path)
    monkeypatch.chdir(tmp_path)
    from lerobot.async_inference.helpers import TimedObservation
    from lerobot.transport import services_pb2

    robot = TinyRobot()
    client = _client(monkeypatch, robot, policy_type, checkpoint, server.address)
    assert client.start(), f"the server refused the policy instructions:\n{server.log.read_text()[-3000:]}"

    # One exchange by hand, through the client's own calls, to see a whole chunk.
    observation = robot.get_observation() | {"task": TASKS[0]}
    client.send_observation(TimedObservation(time.time(), 0, observation, must_go=True))
    actions = client.stub.GetActions(services_pb2.Empty())
    assert actions.data, f"no chunk came back:\n{server.log.read_text()[-3000:]}"
    chunk = pickle.loads(actions.data)  # nosec
    assert [a.get_timestep() for a in chunk] == list(range(CHUNK))
    assert all(a.get_action().shape == (ACTION_DIM,) and bool(a.get_action().isfinite().all()) for a in chunk)

    # Then the client's own control loop performs chunks on the robot, as `robot_client` runs it.
    receiver = threading.Thread(target=client.receive_actions, daemon=True)
    loop = threading.Thread(target=client.control_loop, args=(TASKS[0],), daemon=True)
    receiver.start()
    loop.start()
    deadline = time.monotonic() + 90
    while len(robot.performed) < 2 * CHUNK and loop.is_alive() and time.monotonic() < deadline:
        time.sleep(0.1)
    client.stop()
    loop.join(timeout=10)
    receiver.join(timeout=10)
    assert len(robot.performed) >= 2 * CHUNK, f"{len(robot.performed)} actions performed in 90 s"
    assert all(set(action) == set(robot.action_features) for action in robot.performed)


def test_lerobots_own_server_still_refuses_jepa_wam_with_the_plugin_imported(tmp_path, monkeypatch):
    """The plugin leaves LeRobot as it found it: only `jepawam-policy-server`'s process serves our types."""
    monkeypatch.chdir(tmp_path)
    from lerobot.async_inference.configs import PolicyServerConfig
    from lerobot.async_inference.helpers import RemotePolicyConfig
    from lerobot.async_inference.policy_server import PolicyServer
    from lerobot.transport import services_pb2

    import lerobot_policy_jepawam.cli.policy_server  # noqa: F401

    specs = RemotePolicyConfig("jepa_wam", str(JEPA_WAM_CHECKPOINT), lerobot_features={}, actions_per_chunk=CHUNK)
    context = type("Context", (), {"peer": lambda self: "test"})()
    with pytest.raises(ValueError, match="jepa_wam not supported"):
        PolicyServer(PolicyServerConfig()).SendPolicyInstructions(
            services_pb2.PolicySetup(data=pickle.dumps(specs)), context)
