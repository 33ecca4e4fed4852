"""Writes `checkpoint_v0_1/`: a tiny jepa_wam `pretrained_model` directory as `lerobot-train` saves one (policy
files and both processor pipelines), and `expected.safetensors`, the action chunk it predicts for a fixed
observation and noise. Committed as the package laid out its modules in 0.1.0, so that `test_checkpoint_compat`
shows a checkpoint users saved then still loads and acts the same. Run from the repository root:

    python tests/artifacts/make_checkpoint_v0_1.py
"""

import shutil
import sys
import tempfile
from pathlib import Path

import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.utils.constants import ACTION, OBS_STATE
from safetensors.torch import save_file

sys.path.insert(0, str(Path(__file__).parents[1]))
from helpers import ACTION_DIM, CAMERAS, IMAGE_SIZE, STATE_DIM, TASKS, make_batch, observation, tiny_overrides  # noqa: E402

from lerobot_policy_jepawam.policies.jepa_wam.configuration_jepawam import JepaWamConfig  # noqa: E402
from lerobot_policy_jepawam.policies.jepa_wam.modeling_jepawam import JepaWamPolicy  # noqa: E402
from lerobot_policy_jepawam.policies.jepa_wam.processor_jepawam import make_jepa_wam_pre_post_processors  # noqa: E402
from lerobot_policy_jepawam.testing.tiny import write_tiny_qwen, write_tiny_vjepa  # noqa: E402

OUT = Path(__file__).parent / "checkpoint_v0_1"


def main() -> None:
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        backbones = type("B", (), dict(qwen=write_tiny_qwen(Path(tmp) / "qwen", corpus=TASKS),
                                       vjepa=write_tiny_vjepa(Path(tmp) / "vjepa2_1_tiny.pt")))
        config = JepaWamConfig(**tiny_overrides(backbones) | dict(
            camera_keys=list(CAMERAS), device="cpu", push_to_hub=False,
            input_features={**{cam: PolicyFeature(FeatureType.VISUAL, (3, IMAGE_SIZE, IMAGE_SIZE)) for cam in CAMERAS},
                            OBS_STATE: PolicyFeature(FeatureType.STATE, (STATE_DIM,))},
            output_features={ACTION: PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))}))
        policy = JepaWamPolicy(config).eval()
        # The saved config must not point at files that only existed while it was written.
        config.vjepa_checkpoint, config.qwen_model = "vjepa2_1_tiny.pt", "tiny-qwen"
        g = torch.Generator().manual_seed(1)
        with torch.no_grad():  # weights away from their init, so a load that silently re-initialises shows
            for p in policy.parameters():
                p.add_(0.02 * torch.randn(p.shape, generator=g))
        stats = {OBS_STATE: {"q01": -torch.ones(STATE_DIM), "q99": torch.ones(STATE_DIM),
                             "mean": torch.zeros(STATE_DIM), "std": torch.ones(STATE_DIM),
                             "min": -2 * torch.ones(STATE_DIM), "max": 2 * torch.ones(STATE_DIM)},
                 ACTION: {"q01": -0.5 * torch.ones(ACTION_DIM), "q99": 0.5 * torch.ones(ACTION_DIM),
                          "mean": torch.zeros(ACTION_DIM), "std": torch.ones(ACTION_DIM),
                          "min": -torch.ones(ACTION_DIM), "max": torch.ones(ACTION_DIM)}}
        pre, post = make_jepa_wam_pre_post_processors(config, dataset_stats=stats)
        shutil.rmtree(OUT, ignore_errors=True)
        policy.save_pretrained(OUT)
        pre.save_pretrained(OUT)
        post.save_pretrained(OUT)

        obs = observation(make_batch(batch_size=1, seed=3, with_future=False))
        noise = torch.randn(1, config.chunk_size, ACTION_DIM, generator=torch.Generator().manual_seed(4))
        chunk = post(policy.predict_action_chunk(pre(obs), noise=noise))
        save_file({"noise": noise, "action_chunk": chunk.contiguous()},
                  OUT.parent / "checkpoint_v0_1_expected.safetensors")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
