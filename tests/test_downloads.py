"""V-JEPA weights given as a URL, on a machine that cannot fetch them: the network really unreachable (a closed
local port) and torch's hub cache in a temporary TORCH_HOME."""

import pytest
import torch
from helpers import jepa_config

from lerobot_policy_jepawam.models.vjepa import build_encoder, load_pretrained
from lerobot_policy_jepawam.policies.jepa_wam.modeling_jepawam import JepaWamPolicy
from lerobot_policy_jepawam.policies.pi05_jepa.modeling_pi05jepa import PI05JepaPolicy
from lerobot_policy_jepawam.testing.tiny import tiny_pi05, write_tiny_vjepa

NAME = "vjepa2_1_vitl_dist_vitG_384.pt"
UNREACHABLE = f"http://127.0.0.1:9/vjepa2/{NAME}"  # the discard port: nothing listens, the connection is refused


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    return tmp_path / "torch" / "hub" / "checkpoints"


def test_unreachable_checkpoint_is_one_error_naming_file_url_cache_and_the_local_option(make_config, cache):
    with pytest.raises(RuntimeError) as error:
        JepaWamPolicy(make_config(vjepa_checkpoint=UNREACHABLE))
    message = str(error.value)
    assert message.startswith(f"could not download {NAME} from {UNREACHABLE} to {cache / NAME} (")
    assert "Connection refused" in message and "`--policy.vjepa_checkpoint=PATH`" in message
    assert "\n" not in message and error.value.__cause__ is None and error.value.__suppress_context__
    assert list(cache.iterdir()) == []  # no partial file left to be mistaken for the checkpoint


def test_unreachable_teacher_names_its_own_option(cache):
    with tiny_pi05():
        policy = PI05JepaPolicy(jepa_config(vjepa_teacher_checkpoint=UNREACHABLE))
    with pytest.raises(RuntimeError, match=r"pass a local copy with `--policy\.vjepa_teacher_checkpoint=PATH`"):
        policy.teacher(torch.device("cpu"))


def test_cached_checkpoint_loads_offline_and_a_truncated_one_says_to_delete_it(cache):
    cache.mkdir(parents=True)
    cached = write_tiny_vjepa(cache / NAME)
    load_pretrained(build_encoder("vit_tiny"), UNREACHABLE)  # read from the cache, no connection made

    cached.write_bytes(cached.read_bytes()[: cached.stat().st_size // 2])
    with pytest.raises(RuntimeError) as error:
        load_pretrained(build_encoder("vit_tiny"), UNREACHABLE)
    message = str(error.value)
    assert message.startswith(f"could not read the V-JEPA checkpoint '{cached}' (truncated or corrupted?)")
    assert message.endswith(f"Delete it to download {UNREACHABLE} again, or pass a local copy with "
                            "`--policy.vjepa_checkpoint=PATH`.")
