"""The shims that keep what 0.1.0 saved or took working (compat/), and that each goes by the version it names."""

import importlib
import pkgutil
import re
from importlib.metadata import version

import draccus
from lerobot.configs.policies import PreTrainedConfig
from packaging.version import Version

import lerobot_policy_jepawam.compat
from lerobot_policy_jepawam.cli.common import parse
from lerobot_policy_jepawam.cli.demos import DemosConfig, cli_args
from lerobot_policy_jepawam.compat import flag_spellings
from lerobot_policy_jepawam.policies.pi05_jepa.configuration_pi05jepa import PI05JepaConfig

PACKAGE_VERSION = Version(version("lerobot_policy_jepawam"))


def test_every_version_shim_is_gone_by_the_version_it_names():
    due = {}
    for module in pkgutil.iter_modules(lerobot_policy_jepawam.compat.__path__):
        doc = importlib.import_module(f"lerobot_policy_jepawam.compat.{module.name}").__doc__
        if match := re.search(r"Can go in (\d+\.\d+\.\d+)", doc):
            due[module.name] = Version(match[1])
    assert {"config_keys", "flag_spellings"} <= set(due)  # the docstrings are read
    assert not {name: str(version) for name, version in due.items() if version <= PACKAGE_VERSION}


def test_no_video_is_read_as_video_false():
    assert flag_spellings.respell(["--root=x", "--no-video", "--seed=1"]) == ["--root=x", "--video=false", "--seed=1"]
    assert parse(DemosConfig, cli_args(["--root=x", "--no-video"])).video is False
    assert parse(DemosConfig, cli_args(["--root=x"])).video is None  # the env's own default


def test_a_0_1_pi05_jepa_config_with_tiny_backbones_decodes_and_encodes_without_it():
    """As a config.json is read (the class itself) and as a train_config.json's policy is (the choice type)."""
    config = PI05JepaConfig()
    for declared in (PI05JepaConfig, PreTrainedConfig):
        encoded = draccus.encode(config, declared)
        assert "tiny_backbones" not in encoded and encoded.get("type", "pi05_jepa") == "pi05_jepa"
        decoded = draccus.decode(declared, encoded | {"tiny_backbones": False})
        assert isinstance(decoded, PI05JepaConfig) and draccus.encode(decoded, declared) == encoded
