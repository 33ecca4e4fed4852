"""A preset fills in only what the user did not give: a value given in Python, on the command line or in a saved
config.json wins, even where it equals the field's default."""

import dataclasses
import json

import draccus
import pytest
from lerobot.configs.policies import PreTrainedConfig

from lerobot_policy_jepawam.policies.jepa_wam.configuration_jepawam import PRESETS, JepaWamConfig

DEFAULTS = JepaWamConfig()


def _flag(name: str, value) -> str:
    text = json.dumps(value) if isinstance(value, (list, bool)) or value is None else str(value)
    return f"--{name}={text}"


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_defaults_given_explicitly_win_over_the_preset(preset):
    given = {name: getattr(DEFAULTS, name) for name in PRESETS[preset]}
    from_python = JepaWamConfig(preset=preset, **given)
    from_flags = draccus.parse(JepaWamConfig, args=[f"--preset={preset}", *(_flag(k, v) for k, v in given.items())])
    for name, default in given.items():
        assert getattr(from_python, name) == getattr(from_flags, name) == default, name
    preset_only = JepaWamConfig(preset=preset)
    for name, value in PRESETS[preset].items():  # and without them, the preset's values
        assert getattr(preset_only, name) == value, name


def test_the_issues_two_cases():
    assert JepaWamConfig(preset="robotwin", chunk_size=8, n_action_steps=8).chunk_size == 8
    assert JepaWamConfig(preset="metaworld", future_offset=31).future_offset == 31
    flags = draccus.parse(JepaWamConfig, args=["--future_offset=31", "--preset=metaworld"])
    assert (flags.future_offset, flags.chunk_size) == (31, 32)  # the preset still gives what was not typed


def test_a_preset_list_is_the_configs_own():
    first, second = JepaWamConfig(preset="robotwin"), JepaWamConfig(preset="robotwin")
    first.camera_keys.append("observation.images.extra")
    assert second.camera_keys == PRESETS["robotwin"]["camera_keys"]


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_a_saved_config_reloads_to_the_same_values(preset, tmp_path):
    config = JepaWamConfig(preset=preset, future_offset=31, chunk_size=8, n_action_steps=8, push_to_hub=False)
    config.save_pretrained(tmp_path)
    reloaded = PreTrainedConfig.from_pretrained(tmp_path)
    assert type(reloaded) is JepaWamConfig
    for field in dataclasses.fields(JepaWamConfig):
        assert getattr(reloaded, field.name) == getattr(config, field.name), field.name
    # dataclasses.replace rebuilds from every field: nothing falls back to the preset either
    assert dataclasses.replace(reloaded, dtype="float32").future_offset == 31
